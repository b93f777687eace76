# Every stage and table at the smallest size that still runs them: CI runs it in under 3 minutes. The figures mean nothing.
name: smoke
tasks: [ButtonPress, SpongeWipe]  # SpongeWipe brings a challenging setting (height)
settings: [standard, height, position, lighting, pull]  # evaluated settings; each task runs those it has
setting_params:       # held in demos and evaluation alike, per task
  ButtonPress: {x: 0.56, y: 0.0, height: 0.06}
episodes: 2           # expert demonstrations per task (>= 2: one is held out)
collect_workers: 1     # env processes of the collection (1: in this process)
image_size: 32
patch_size: 16        # null: the model preset's
model: tiny           # policy size preset (tiny | small | paper)
optim: tiny           # configs/optim/<name>.yaml
tpe_steps: 4
train_steps: 6
policy_steps: null         # null, or {family: steps} in place of train_steps for a policy family (e.g. {rdp: 6000})
batch_size: 2
task_weights: null    # windows per task: null (proportional to their windows) | uniform | {task: weight}
freeze_tpe_steps: 0
ema: false
augment: false
seeds: [0]            # training seeds of every method
ci_seeds: [0, 1]      # training seeds of full and the strongest baseline (the seed intervals)
rollouts: 2           # per task, setting and seed (the issue's >= 20 holds from quick up)
max_steps: 12         # control steps per rollout: null (the task's timeout), one cap, or {task: cap}
eval_seed: 0          # rollout i of every method is seeded eval_seed + i (paired comparisons)
latency: paper        # sim-time inference latency preset (paper | zero)
probes: [zero_taxels, shuffle_fingers, mask_finger, blank_images]  # reliance probes of full (seed: the first of seeds)
probe_settings: [standard]
probe_tasks: null     # null: every task of the probe settings
execution_settings: [standard]  # the execution baselines' cells (same full checkpoint, other schedules): settings, and tasks (null: the suite's)
execution_tasks: [ButtonPress]
num_threads: 2        # torch threads of the training cells (evaluation cells use 1)
