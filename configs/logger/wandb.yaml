# TorchRL loggers: wandb (offline: no network needed; upload later with `wandb sync <run>/wandb/offline-run-*`)
# plus CSV (<run>/csv/<exp>/scalars/<metric>.csv).
backends: [wandb, csv]
wandb:
  offline: true
  project: retouch-rl
