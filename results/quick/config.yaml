suite:
  name: quick
  tasks:
  - ButtonPress
  settings:
  - standard
  - sensor_drift
  setting_params:
    ButtonPress:
      x: 0.56
      'y': 0.0
      height: 0.06
  episodes: 50
  collect_workers: 2
  image_size: 64
  patch_size: 16
  model: small
  optim: quickstart
  tpe_steps: 150
  train_steps: 1400
  policy_steps:
    rdp: 6000
  batch_size: 8
  task_weights: uniform
  freeze_tpe_steps: 50
  ema: true
  augment: false
  seeds:
  - 0
  ci_seeds:
  - 0
  - 1
  - 2
  rollouts: 20
  max_steps:
    ButtonPress: 300
  eval_seed: 0
  latency: paper
  probes:
  - zero_taxels
  - shuffle_fingers
  - mask_finger
  - blank_images
  probe_settings:
  - standard
  probe_tasks:
  - ButtonPress
  execution_settings:
  - standard
  - sensor_drift
  execution_tasks:
  - ButtonPress
  num_threads: 2
methods: all
tasks: null
seeds: null
launcher: local
workers: 2
ray:
  address: null
  num_cpus: 2
  log_to_driver: false
eval:
  collector: single
  workers: auto
report_only: false
work_dir: null
results_dir: null
