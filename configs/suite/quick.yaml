# A first look on the 2-core CPU in at most 150 minutes (resumable). ButtonPress is the one task the small policy learns
# at this scale (docs/learning.md, section 8): a second task scored 0 for every method and took 3/4 of the evaluation
# time (results/quick, December 2026). ButtonPress has none of the paper's four challenging settings (height, position,
# lighting and pull belong to SpongeWipe, CobGrasp, LiquidTransfer and BottleGrasp, none learned here), so the
# challenging table is the simulator's tactile fault: one finger's offset drifts from a random time (envs/sensor.py).
name: quick
tasks: [ButtonPress]
settings: [standard, sensor_drift]
setting_params:
  ButtonPress: {x: 0.56, y: 0.0, height: 0.06}
episodes: 50          # per task
collect_workers: 2     # env processes of the collection (1: in this process)
image_size: 64
patch_size: 16
model: small
optim: quickstart
tpe_steps: 150
train_steps: 1400     # about 5 min per policy on 2 cores; 1400 single-task steps press at 0.75 (docs/learning.md)
policy_steps: {rdp: 6000}  # an RDP step is ~5x cheaper than ReTouch's (1.2M parameters, no image transformer)
batch_size: 8
task_weights: uniform
freeze_tpe_steps: 50
ema: true
augment: false
seeds: [0]
ci_seeds: [0, 1, 2]
rollouts: 20
max_steps: {ButtonPress: 300}  # 6 s of sim time; the expert needs about 2.5 s
eval_seed: 0
latency: paper
probes: [zero_taxels, shuffle_fingers, mask_finger, blank_images]
probe_settings: [standard]
probe_tasks: [ButtonPress]
execution_settings: [standard, sensor_drift]  # the execution baselines under a tactile disturbance; pull is BottleGrasp's, not learned here
execution_tasks: [ButtonPress]
num_threads: 2
