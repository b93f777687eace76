# A first look on the 2-core CPU in at most 150 minutes (resumable). ButtonPress is the task the small policy learns
# at this scale (docs/learning.md); SpongeWipe carries a challenging setting (unseen heights), and shows what it does not
# learn. BottleGrasp's pull needs 13 s rollouts (the expert holds by 11.5 s): 20 of them per cell would double the time.
name: quick
tasks: [ButtonPress, SpongeWipe]
settings: [standard, height, position, lighting, pull]
setting_params:
  ButtonPress: {x: 0.56, y: 0.0, height: 0.06}
episodes: 50          # per task
collect_workers: 2     # env processes of the collection (1: in this process)
image_size: 64
patch_size: 16
model: small
optim: quickstart
tpe_steps: 150
train_steps: 1800     # about 6 min per policy on 2 cores (11 policies: 7 variants, 2 more seeds of 2)
batch_size: 8
task_weights: uniform # SpongeWipe's demos are 4x longer than ButtonPress's: proportional draws would starve ButtonPress
freeze_tpe_steps: 50
ema: true
augment: false
seeds: [0]
ci_seeds: [0, 1, 2]
rollouts: 20
max_steps: {ButtonPress: 300, SpongeWipe: 500}  # 6 and 10 s of sim time; the experts need about 2.5 and 8.5 s
eval_seed: 0
latency: paper
probes: [zero_taxels, shuffle_fingers, mask_finger, blank_images]
probe_settings: [standard]
probe_tasks: [ButtonPress]  # the task the policy learns at this scale: a drop can only show where there is a score
execution_settings: [standard]  # the execution baselines on the touch-critical task the policy learns here; pull is BottleGrasp's, which it does not
execution_tasks: [ButtonPress]
num_threads: 2
