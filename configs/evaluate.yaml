# retouch-rl evaluate: rubric scores per task and setting [SPEC 7], under an execution schedule [SPEC 5].
# Example: retouch-rl evaluate checkpoint=runs/train/<run>/policy.safetensors tasks=all settings=[standard,pull] rollouts=20
#          retouch-rl evaluate policy=expert tasks=ButtonPress rollouts=5
defaults:
  - sensor: default   # the tactile skin's errors; sensor=ideal for the true taxel forces
  - _self_
policy: retouch       # retouch (a checkpoint of any trained family under the schedule) | expert (the scripted experts)
checkpoint: null      # deployable export folder, training checkpoint, or train run folder
tasks: all            # all, one task, or a list [ButtonPress,BottleGrasp]
task_modules: null    # tasks of your own to import first: a list of .py files or module names, e.g. [examples/tutorial_task.py]
settings: standard    # one setting or a list [standard,pull]; each task runs the settings it has (pull: BottleGrasp only)
rollouts: 20          # per task and setting; with collector=single rollout i is seeded seed + i
collector: single     # single (env.rollout here, rollout i from seed + i) | multi_sync | multi_async | distributed | ray: the rollouts run on `workers` envs through that TorchRL collector; worker w's env is seeded seed + w once and plays its episodes back to back, worker-major (docs/execution.md)
workers: auto         # envs of the collector (auto: 1 for single, 2 for the others; multi_sync/multi_async need >= 2)
schedule: blocking    # blocking | nonblocking | no_intra_chunk | fixed_latents | the execution baselines temporal_ensemble | rtc | async_blend (full passes only; docs/execution.md)
                      # a ViTacFormer checkpoint never refines: blocking is refused; schedule=temporal_ensemble is ACT's
schedule_options: null  # an execution baseline's options, e.g. {execution_horizon: 6, guidance_beta: 2} (StreamOptions in collectors/schedules.py; null: its defaults)
offsets: [4, 8, 12]   # refinement offsets within the 16-step chunk
precision: auto       # auto (bf16 on a CUDA device with bf16, else fp32) | bf16 | fp32: the policy's inference (docs/runtime.md)
compile: none         # none | default (torch.compile of the action expert) | reduce-overhead (also CUDA graphs on CUDA)
latency:              # sim-time inference latency (latency=<preset> is short for latency.preset=<preset>)
  preset: paper       # paper (52.25 / 19.54 ms) | zero | null to use the fields below
  mode: fixed         # fixed | measured (the model's own wall time; not reproducible)
  full_ms: 52.25
  refine_ms: 19.54
setting_params: null  # overrides of the settings' parameters, e.g. {height: 0.06}, or per task {ButtonPress: {x: 0.56}}
seed: 0               # rollout i is seeded seed + i (other collectors: worker w seed + w)
image_size: 96        # rendered view size
videos: 2             # mp4s per task and setting (the first rollouts); 0: none
max_steps: null       # null: the task's timeout (60 s, 120 s for CabinetRetrieval/LiquidTransfer)
out_dir: null         # null: Hydra's run folder
probes: []            # reliance probes, each scored on the same seeds: [zero_taxels,shuffle_fingers,mask_finger,blank_images]; writes probes/<probe>/ and reliance.md/json (docs/execution.md)
probe_finger: null    # mask_finger's finger, by the layout's name (thumb, index, middle, ring, little); null: the layout's first (the thumb)
