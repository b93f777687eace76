# Data group for tests and smoke runs: small batches, same augmentation as the default.
defaults:
  - default
  - _self_

batch_size: 4
