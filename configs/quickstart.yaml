# retouch-rl quickstart: collect -> pretrain TPE -> train small -> evaluate (blocking, no_intra_chunk) -> table.
# Example: retouch-rl quickstart            (the built-in default, sized for <= 15 min on 2 CPU cores)
#          retouch-rl quickstart preset=tiny optim_preset=tiny image_size=32 train_steps=50 rollouts=2   (a smoke run)
task: ButtonPress     # one task of retouch_rl.envs.TASKS
setting_params:       # the pedestal held at one place; its button's actuation force stays hidden (1-6 N), so
  x: 0.56             # touch still decides the press. With the place drawn too, 1.4k steps do not learn to
  y: 0.0              # read it from the images (docs/learning.md); null: the task's own ranges
  height: 0.06
episodes: 60          # expert demonstrations collected (about 95 steps each)
image_size: 64        # rendered views, and the policy's input size (the small preset's 96 costs 2.3x per step)
patch_size: 16        # ViT patch of the image tokens: 16 per 64 px view (the preset's 8: 64 per view, 2x per step); null: the preset's
collect_workers: 2    # env processes while collecting
preset: small         # policy size preset: tiny | small | paper (PolicyConfig presets)
optim_preset: quickstart  # configs/optim/<name>.yaml
augment: false        # SPEC 6 augmentation; off for this short run: a random crop or rotation of the
                      # front view moves the button by about its own radius, and 1.4k steps cannot average that out
tpe_steps: 150        # stage-1 updates
train_steps: 2400     # stage-2 updates (about 5 min on 2 cores; docs/learning.md has the curve)
batch_size: 8         # windows per update in both training stages
freeze_tpe_steps: 50  # stage-2 updates with the pretrained TPE frozen first
ema: true            # train keeps an EMA of the weights and exports it (ema.enabled): 0.35 -> 0.75 on seed 1
rollouts: 20          # per schedule; rollout i is seeded seed + i
max_steps: 1500       # cap per rollout: 30 s of sim time, half the task's 60 s timeout (the expert needs about 2 s)
latency: paper        # fixed sim-time latency preset (paper | zero)
videos: 1             # mp4s per schedule
num_threads: 2        # torch threads for the training stages (each evaluation process uses 1)
progress: true        # progress bars
seed: 0               # every stage's seed (collect, training, rollouts)
out_dir: null         # null: Hydra's run folder
