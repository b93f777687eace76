# retouch-rl run-robot: a policy on a robot at its control rate (50 Hz), with a latency log per chunk (docs/runtime.md).
# Example: retouch-rl run-robot robot=sim checkpoint=runs/train/<run>/policy.safetensors task=ButtonPress seconds=60
#          retouch-rl run-robot robot=sim server=ws://127.0.0.1:8000 task=ButtonPress seconds=60 latency.mode=measured
robot: sim            # sim: the MuJoCo env stepped in real time (a real hand implements retouch_rl.runtime.Robot)
checkpoint: null      # a local policy: export folder, training checkpoint or train run folder
server: null          # or a remote one: ws://host:port of `retouch-rl serve` (give one of checkpoint / server)
connect_timeout: 30.0 # seconds to wait for the server to accept the connection (it may still be loading)
task: ButtonPress     # the simulated robot's task (one the policy was trained on)
setting: standard     # one of the task's settings
setting_params: null  # overrides of the setting's parameters, e.g. {height: 0.06}
seconds: 10.0         # wall-clock length of the run
schedule: blocking    # blocking | nonblocking | no_intra_chunk | fixed_latents
offsets: [4, 8, 12]   # refinement offsets within the 16-step chunk
latency:              # when results land, and the budget deadline misses are counted against
  mode: fixed         # fixed: on the control step the sim-time collector lands them (waits if late) | measured: when done
  preset: paper       # paper (52.25 / 19.54 ms) | zero | null to use the two fields below
  full_ms: 52.25      # full-pass latency (budget), ms
  refine_ms: 19.54    # refinement latency (budget), ms
lockstep: false       # true: the sim steps once per command instead of on its own 50 Hz clock (repeatable)
image_size: null      # the sim's camera size (null: the policy's image_size)
seed: 0               # the sim's episode seed and the policy's noise seed
warmup: true          # one untimed full pass + refinement before the clock starts
num_threads: null     # torch threads (null: torch's default)
out_dir: null         # null: Hydra's run folder
