# TorchRL's CSVLogger only: <run>/csv/<exp>/scalars/<metric>.csv, one "step,value" row per log.
backends: [csv]
