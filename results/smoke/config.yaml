suite:
  name: smoke
  tasks:
  - ButtonPress
  - SpongeWipe
  settings:
  - standard
  - height
  - position
  - lighting
  - pull
  setting_params:
    ButtonPress:
      x: 0.56
      'y': 0.0
      height: 0.06
  episodes: 2
  collect_workers: 1
  image_size: 32
  patch_size: 16
  model: tiny
  optim: tiny
  tpe_steps: 4
  train_steps: 3
  batch_size: 2
  task_weights: null
  freeze_tpe_steps: 0
  ema: 3
  augment: false
  seeds:
  - 0
  ci_seeds:
  - 0
  - 1
  rollouts: 2
  max_steps: 12
  eval_seed: 0
  latency: paper
  probes:
  - zero_taxels
  - shuffle_fingers
  - mask_finger
  - blank_images
  probe_settings:
  - standard
  probe_tasks: null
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
work_dir: /tmp/xx
results_dir: null
