# retouch-rl learning-curve: rubric scores of train runs' snapshots against their training minutes.
# Example: retouch-rl learning-curve runs=[runs/train/<a>,runs/train/<b>] labels=[button,sponge] rollouts=10 image_size=64
#          (train each run with snapshot_every=N; docs/learning.md has the figures)
runs: null            # train run folders, each with snapshots/ (train snapshot_every=N)
labels: null          # one name per run for the table and the plot; null: the folder names
rollouts: 10          # per task and snapshot; rollout i is seeded seed + i
schedule: blocking    # blocking | nonblocking | no_intra_chunk | fixed_latents
latency: paper        # fixed sim-time latency preset (paper | zero)
setting_params: null  # as in evaluate: for every task, or per task {ButtonPress: {x: 0.56}}
image_size: 64        # rendered view size: the runs' own
max_steps: 1500       # cap per rollout (30 s of sim time); null: the task's timeout
workers: 2            # evaluation processes (one torch thread each)
seed: 0               # rollout i is seeded seed + i
out_dir: null         # null: Hydra's run folder
