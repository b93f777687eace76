# retouch-rl pretrain_tpe: stage 1, the Tactile-Patch Encoder with patch heads [SPEC 2].
# Example: retouch-rl pretrain_tpe data.dir=data/xht_sim model=small
# Ablation: retouch-rl pretrain_tpe -m data.dir=... pretrain_tpe_loss=three_head,single_head
defaults:
  - model: small                   # the encoder widths follow model.tpe_preset, so train can load them
  - data: default
  - pretrain_tpe_loss: three_head  # three_head | single_head (helper A's loss config)
  - optim: small
  - logger: wandb
  - _self_

seed: 0
device: auto
num_threads: null   # torch intra-op threads (null: torch's default); 1 is fastest on a busy CPU
precision: auto
steps: 2000         # paper: 20k updates
batch_size: 32      # windows per rank (paper: 32 global); each gives frames.history + frames.future frames
frames:
  history: 2        # drawn from the window's 10 observed frames
  future: 2         # drawn from the window's in-episode future frames
tasks: null
log_every: 10
ckpt_every: 500
eval_every: 500     # the six held-out diagnostics; also at the end
eval_batches: 8
check_ranks_every: 0  # DDP: every N steps assert all ranks hold identical weights (0: off)
progress: true
resume: false       # continue out_dir's run; refused unless the config equals the checkpoint's (see train.yaml)
extend: false       # with resume=true: a new, larger steps budget, the lr schedule re-stretched (see train.yaml)
out_dir: null
