# retouch-rl train: stage 2, one policy over the tasks of a demonstration dataset [SPEC 3-6].
# Example: retouch-rl train data.dir=data/xht_sim model=small variant=full tpe_init=runs/pretrain_tpe/<run>/encoder.safetensors
# Sweep:   retouch-rl train -m data.dir=... variant=full,no_tpe,pi0
defaults:
  - model: small      # tiny | small | paper (PolicyConfig presets)
  - variant: full     # full and every ablation/baseline of SPEC 9
  - data: default     # data.dir, augmentation, task weights
  - optim: small      # AdamW + warmup + cosine; optim=paper is the paper's 2.5e-5 -> 2.5e-6
  - logger: wandb     # wandb offline + CSV; logger=csv for CSV only
  - _self_

policy: retouch       # the policy family: retouch | vitacformer | rdp. The baselines take model=<tiny|small|paper> and
                      # model.<views|image_size|vision|patch_size|keypoints|conv_channels>. vitacformer: best.pt is the
                      # lowest eval/loss and the export is from it; rdp: two stages, EMA weights exported (docs/policy.md)
rdp:                  # policy=rdp only (training/rdp_family.py); other RDPConfig fields: +rdp.<field>=...
  tokenizer_steps: null  # stage-1 (Asymmetric Tokenizer) updates of `steps`, a multiple of log_every; null: half
  kl_weight: 1.0e-6   # App. B: L1 + 1e-6 KL
seed: 0               # weights, window draws, augmentation and flow-matching noise
device: auto          # auto | cpu | cuda
num_threads: null     # torch intra-op threads (null: torch's default); 1 is fastest on a busy CPU
precision: auto       # auto: bf16 autocast where the device has it, float32 on CPU | bf16 | fp32
steps: 2000           # optimizer steps (paper: 80k)
batch_size: 8         # per rank (paper: 8 global)
tasks: null           # null: every task in the data; or a list, e.g. [BottleGrasp, SpongeWipe]
                      # (the task ids and the policy's task embedding follow the dataset's task list)
task_modules: null    # tasks of your own to import: a list of .py files or module names, e.g. [examples/tutorial_task.py]
tpe_init: null        # stage-1 encoder (pretrain_tpe's encoder.safetensors); null: TPE from scratch
freeze_tpe_steps: 500 # TPE copies held at lr 0 for these first steps (paper: 5000)
state_noise: 0.0      # std of Gaussian noise on the experts' normalized state input in training (0: off), against
                      # the shortcut from the arm's position to its goal (at 0.5 it did not help: docs/learning.md)
ema:                  # an exponential moving average of the weights, exported instead of them when enabled
  enabled: false
  decay: 0.999
log_every: 10         # >= 1
ckpt_every: 500       # periodic checkpoint (a multiple of log_every); a final one is always written
eval_every: 500       # held-out losses (also at the end); 0: only at the end
eval_batches: 4       # held-out batches per evaluation (>= 1)
snapshot_every: 0     # keep the deployable policy every N steps and at the end in snapshots/, with the run's
                      # minutes so far (retouch-rl learning-curve scores them); 0: off
best_metric: eval/fae_mse  # held-out FAE action MSE: its lowest evaluation is kept as checkpoints/best.pt; null: none
find_unused_parameters: false  # DDP: set true only for a variant with parameters unused by the loss
check_ranks_every: 0  # DDP: every N steps assert all ranks hold identical weights (0: off)
progress: true        # a progress bar
resume: false         # true: continue the run in out_dir from checkpoints/last.pt, step for step. Refused (naming
                      # each field) unless the config equals the checkpoint's, except resume, extend, out_dir,
                      # data.dir (the data is checked by its split id), progress, logger, ckpt_every,
                      # check_ranks_every (num_threads counts: it changes float sums)
extend: false         # with resume=true: continue to a new, larger `steps` budget; the warmup + cosine lr schedule
                      # is re-stretched to the new total (from the checkpoint's step on, the lr a run planned with
                      # the new steps would have there), so a finished run is not stuck at lr_final
out_dir: null         # null: Hydra's run folder (runs/train/<date>/<time>)
