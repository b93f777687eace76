# Data group: the demonstration folder and how training windows are sampled from it
# (retouch_rl.data.loader_from_config; docs/dataset.md). Example: data.dir=data/xht_sim
dir: null             # dataset folder written by `retouch-rl collect` (or a LeRobot import)
batch_size: 32        # windows per batch and rank (recipes override it with their own batch_size)
seed: 0               # sampler seed: batch k is a pure function of (seed, rank, k)
task_weights: null    # null: proportional to each task's windows | uniform | {BottleGrasp: 2.0, ...}
mode: random          # random: infinite, with replacement | epoch: every window once per epoch
shuffle: true         # epoch mode only
key_names: ours       # batch names: ours | torchrl: torchrl.data.vla's (retouch_rl/vla_keys.py); ReTouchLoss reads both
augment:              # SPEC 6
  enabled: true
  brightness: 0.3     # colour jitter on every view
  contrast: 0.4
  saturation: 0.5
  crop_area: 0.95     # base view only: random crop keeping 95% of the area ...
  rotation_deg: 5.0   # ... and a random rotation within +-5 degrees
  base_view: front
tactile_augment:      # sensor errors on the observed tactile windows (retouch_rl/data/tactile_augment.py); 0 = off
  dropout: 0.0        # probability a taxel reads 0 in a frame
  gain_drift: 0.0     # std of a per-finger gain factor
  dead_taxels: 0.0    # probability a taxel reads 0 in every frame of a sample
  noise: 0.0          # additive noise std, N
  time_jitter: 0      # the tactile stream lags by 0..k frames
