# retouch-rl pretrain_tpe: stage 1, the Tactile-Patch Encoder with patch heads [SPEC 2].
# Example: retouch-rl pretrain_tpe data.dir=data/xht_sim model=small
# Ablation: retouch-rl pretrain_tpe -m data.dir=... pretrain_tpe_loss=three_head,single_head
defaults:
  - model: small                   # the encoder widths follow model.tpe_preset, so train can load them
  - data: default
  - pretrain_tpe_loss: three_head  # three_head | single_head
  - optim: small
  - logger: wandb
  - _self_

seed: 0             # weights, window draws and augmentation
device: auto        # auto (cuda:<local rank> if available, else cpu) | cpu | cuda
num_threads: null   # torch intra-op threads (null: torch's default); 1 is fastest on a busy CPU
precision: auto     # auto (bf16 autocast on GPUs that have it, else float32) | bf16 | fp32
steps: 2000         # paper: 20k updates
batch_size: 32      # windows per rank (paper: 32 global); each gives frames.history + frames.future frames
frames:             # tactile frames per window fed to the encoder
  history: 2        # drawn from the window's 10 observed frames
  future: 2         # drawn from the window's in-episode future frames
tasks: null         # train on these tasks only ([ButtonPress,CobGrasp]); null: all in the dataset
log_every: 10       # steps between logged metrics
ckpt_every: 500     # steps between checkpoints (checkpoints/last.pt; a kill loses at most these)
eval_every: 500     # the six held-out diagnostics; also at the end
eval_batches: 8     # held-out batches per diagnostic
check_ranks_every: 0  # DDP: every N steps assert all ranks hold identical weights (0: off)
progress: true      # a progress bar
resume: false       # continue out_dir's run; refused unless the config equals the checkpoint's (see train.yaml)
extend: false       # with resume=true: a new, larger steps budget, the lr schedule re-stretched (see train.yaml)
out_dir: null       # null: Hydra's run folder (runs/pretrain_tpe/<date>/<time>)
