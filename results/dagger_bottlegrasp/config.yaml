optim:
  name: finetune
  lr: 0.0001
  lr_final: 1.0e-05
  warmup_steps: 20
  weight_decay: 0.0001
  betas:
  - 0.9
  - 0.95
  eps: 1.0e-08
  grad_clip: 1.0
logger:
  backends:
  - csv
checkpoint: /work/runs/bq1/train
data:
  dir: /work/runs/bq0/demos
  augment:
    enabled: false
tasks:
- BottleGrasp
settings:
- pull
eval_settings: null
rounds: 3
episodes_per_round: 16
max_steps: 2000
beta:
  schedule: linear
  start: 0.5
  end: 0.0
  decay: 0.5
curriculum:
- setting_params: null
  disturbance: {}
- setting_params:
    pull_after_s:
    - 0.5
    - 1.5
    pull_rate:
    - 0.02
    - 0.06
    pull_stiffness:
    - 200
    - 400
  disturbance: {}
setting_params:
  x: 0.53
  'y': 0.0
mix:
  new_fraction: 0.5
  round_decay: 1.0
steps_per_round: 1200
batch_size: 8
ema:
  enabled: true
  decay: 0.99
eval:
  rollouts: 20
  seed: 1000
  schedule: temporal_ensemble
  latency: paper
collector: auto
workers: auto
eval_workers: 2
frames_per_batch: 64
seed: 0
num_threads: 2
log_every: 10
progress: false
out_dir: /work/runs/dg3
