"""Training infrastructure shared by the recipes: checkpoints, schedules, EMA, DDP, logging, plots.

Nothing here knows about a particular model: the recipes (``retouch_rl/recipes/``) hand in the
module, the loss and the data loader, and this package runs the loop around them.
"""
