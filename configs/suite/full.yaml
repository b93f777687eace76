# The paper's scale [SPEC 6, 7]: seven tasks, 900 demonstrations, the paper preset; for GPUs and clusters (launcher=ray).
name: full
tasks: [PipettePress, BottleGrasp, CobGrasp, SpongeWipe, ButtonPress, CabinetRetrieval, LiquidTransfer]
settings: [standard, height, position, lighting, pull]
setting_params: null
episodes: 129         # 7 x 129 ~ the paper's 900
collect_workers: 8     # env processes of the collection (1: in this process)
image_size: 224
patch_size: null
model: paper
optim: paper
tpe_steps: 20000
train_steps: 80000
policy_steps: null        # null, or {family: steps} in place of train_steps for a policy family
batch_size: 8
task_weights: null    # windows per task: null (proportional to their windows) | uniform | {task: weight}
freeze_tpe_steps: 5000
ema: false
augment: true
seeds: [0]
ci_seeds: [0, 1, 2]
rollouts: 20
max_steps: null       # the task's timeout (60 s, 120 s for CabinetRetrieval and LiquidTransfer)
eval_seed: 0
latency: paper
probes: [zero_taxels, shuffle_fingers, mask_finger, blank_images]
probe_settings: [standard]
probe_tasks: null     # null: every task of the probe settings
execution_settings: [standard, pull]  # the execution baselines: a touch-critical task and the pull setting (BottleGrasp's)
execution_tasks: [ButtonPress, BottleGrasp]
num_threads: 8
