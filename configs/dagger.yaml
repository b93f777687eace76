# retouch-rl dagger: DAgger-style online finetuning under disturbances, the scripted experts as labellers.
# Example: retouch-rl dagger checkpoint=runs/train/<run> data.dir=data/demos tasks=[BottleGrasp] settings=[pull] rounds=3 episodes_per_round=8
defaults:
  - optim: finetune   # each round's AdamW + warmup + cosine (configs/optim/finetune.yaml)
  - logger: csv       # each round's training metrics (csv | wandb | none)
  - _self_
checkpoint: null      # the imitation-trained policy: a train run folder or its training checkpoint (*.pt; the HAE is finetuned too)
data:                 # the demonstrations (read, never written)
  dir: null           # the demonstrations that policy was trained on: mixed into every round's batches
  augment:
    enabled: false    # SPEC 6 image augmentation of the demo windows (as the policy was trained; the quickstart's is off)
tasks: all            # the policy's tasks to roll out (all: every task it was trained on)
settings: [pull, height, position, sensor_drift]  # rollout settings; each task runs those it has (and is skipped if none)
eval_settings: null   # evaluated after each round at beta = 0, with standard; null: the rollout settings
rounds: 3             # DAgger rounds; rerunning the same out_dir resumes at the stage a killed run reached
episodes_per_round: 8 # learner rollouts per task and setting, each round
max_steps: 1000       # control steps per rollout (training and evaluation)
beta:                 # probability that the expert drives a chunk, per round r = 1..rounds
  schedule: linear    # linear: start -> end over the rounds | exponential: start * decay^(r - 1)
  start: 0.5
  end: 0.0
  decay: 0.5
curriculum:           # per round (the last entry repeats): settings' parameters and disturbances (envs/disturbance.py)
  - setting_params: null   # e.g. {pull_rate: [0.02, 0.1]}, or per task {BottleGrasp: {pull_rate: [0.02, 0.1]}}
    disturbance: {}        # e.g. {push_prob: 0.01, push_force: [0.5, 2.0], friction_drop_prob: 0.3}
setting_params: null  # held in every round, rollouts and evaluation alike (e.g. the demos' fixed layout {x: 0.53, y: 0.0})
mix:                  # how each finetuning batch mixes demonstrations and DAgger labels
  new_fraction: 0.5   # share of each training batch drawn from the aggregated DAgger rounds
  round_decay: 1.0    # weight of an aggregated window per round of age (1: every round alike; 0.5: halves per round)
steps_per_round: 600  # finetuning steps each round, from the latest checkpoint
batch_size: 8         # windows per finetuning step (demonstrations and labels together)
ema:                  # an EMA of the finetuned weights, evaluated and passed on to the next round
  enabled: true
  decay: 0.99
eval:                 # the per-round evaluation at beta = 0 (its schedule and latency are also the rollouts')
  rollouts: 20        # per task and setting, seeds seed..seed+rollouts-1: the same episodes every round
  seed: 1000          # apart from the training rollouts' seeds
  schedule: blocking  # the execution schedule of every rollout (docs/execution.md)
  latency: paper      # paper | zero (fixed sim-time latency)
collector: auto       # the rollouts' TorchRL collector: auto | single | multi_sync | multi_async | distributed | ray
workers: auto         # its envs (auto: min(2, cpus))
eval_workers: 2       # evaluation processes (one setting each at a time)
frames_per_batch: 64  # collector steps per worker and batch
seed: 0               # rollouts, finetuning batches and noise; round r's streams derive from (seed, r)
num_threads: 2        # torch threads while finetuning
log_every: 10         # finetuning metrics every N steps (checkpoints every quarter round)
progress: true        # progress bars
out_dir: null         # null: Hydra's run folder
