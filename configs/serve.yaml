# retouch-rl serve: serve a policy over websockets + msgpack for a robot computer (docs/runtime.md).
# Example: retouch-rl serve checkpoint=runs/train/<run>/policy.safetensors port=8000
#          then: retouch-rl run-robot robot=sim server=ws://127.0.0.1:8000 task=ButtonPress seconds=60
checkpoint: null      # deployable export folder, training checkpoint, or train run folder
host: 127.0.0.1       # interface to bind: loopback by default (the protocol has no authentication)
port: 8000            # TCP port; 0 picks a free one (written to server.json in the run folder)
max_message_mb: 8.0   # a larger request gets an error reply; one over twice this closes its connection
seconds: null         # stop after this many seconds (null: serve until Ctrl-C)
device: cpu           # where the policy runs: cpu | cuda | cuda:<index>
precision: auto       # auto (bf16 on a CUDA device with bf16, else fp32) | bf16 | fp32; outputs stay float32 (docs/runtime.md)
compile: none         # none | default (torch.compile of the action expert) | reduce-overhead (also CUDA graphs on CUDA); compiles before serving
seed: 0               # noise seed of each connection, for full_pass requests that send no noise
num_threads: null     # torch threads (null: torch's default)
out_dir: null         # null: Hydra's run folder
