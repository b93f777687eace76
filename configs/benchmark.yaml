# retouch-rl benchmark: the paper's three tables in simulation (main, challenging settings, ablations), with reliance probes.
# Example: retouch-rl benchmark suite=quick                      (2-core CPU, resumable: rerun the same command after a kill)
#          retouch-rl benchmark suite=smoke launcher=ray          (every cell a Ray task on a local cluster)
#          retouch-rl benchmark suite=full launcher=ray ray.address=auto methods=[full,pi0] seeds=[0,1,2]
defaults:
  - suite: quick      # smoke (CI, < 3 min) | quick (<= 150 min on 2 cores) | full (the paper's scale, GPUs and clusters)
  - _self_
methods: all          # all, or a list of full pi0 pi0_tactile tactile_vla vitacformer rdp no_intra_chunk fixed_latents no_future_tactile nonblocking no_tpe temporal_ensemble rtc async_blend (full is always run)
tasks: null           # null: the suite's tasks; or a list [ButtonPress,SpongeWipe]
seeds: null           # null: the suite's training seeds of every method; or a list [0]
launcher: local       # local (training here, evaluations in `workers` processes) | ray (every cell a Ray task)
workers: 2            # local: evaluation processes side by side (one core each)
ray:                  # launcher=ray: where the cells run
  address: null       # null: start a local Ray cluster of num_cpus cores; auto or ray://host:port: join a cluster (work_dir must be shared)
  num_cpus: 2         # cores of the local cluster
  log_to_driver: false  # true: every cell's output on this terminal
eval:                 # how each evaluation cell runs its rollouts
  collector: single   # single (env.rollout in the cell) | multi_sync | multi_async | distributed | ray: TorchRL's collector over `workers` envs (seeded per worker, so other scores than single's)
  workers: auto       # envs of that collector (auto: 1 for single, 2 for the others)
report_only: false    # true: only write the tables of the cells finished so far (a run under way, or cut short); run nothing
work_dir: null        # demos, checkpoints and per-cell outputs; null: runs/benchmark/<suite>
results_dir: null     # the tables, plots and provenance; null: results/<suite>
