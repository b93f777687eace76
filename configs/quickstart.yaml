# retouch-rl quickstart: collect -> pretrain TPE -> train small -> evaluate (blocking, no_intra_chunk) -> table.
# Example: retouch-rl quickstart            (the built-in default, sized for <= 15 min on 2 CPU cores)
#          retouch-rl quickstart preset=tiny optim_preset=tiny image_size=32 train_steps=50 rollouts=2   (a smoke run)
task: ButtonPress     # one task of retouch_rl.envs.TASKS
episodes: 12          # expert demonstrations collected
image_size: 96        # rendered views (the small policy's input size)
collect_workers: 1    # env processes while collecting
preset: small         # policy size preset (configs/model/<preset>.yaml)
optim_preset: small   # configs/optim/<name>.yaml
tpe_steps: 150        # stage-1 updates
train_steps: 400      # stage-2 updates
batch_size: 8
freeze_tpe_steps: 50
rollouts: 10          # per schedule; rollout i is seeded seed + i
max_steps: 300        # cap per rollout (6 s of sim time; the expert presses the button in about 2 s)
latency: paper        # fixed sim-time latency preset (paper | zero)
videos: 1             # mp4s per schedule
num_threads: 1        # torch threads (1 is fastest on a shared 2-core CPU)
progress: true
seed: 0
out_dir: null         # null: Hydra's run folder
