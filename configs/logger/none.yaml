# No metric files (the in-memory history still feeds the end-of-run plots and checkpoints).
backends: []
