# retouch-rl diagnose-refinement: One-shot vs ReTouch on held-out demos [SPEC 8].
# Example: retouch-rl diagnose-refinement checkpoint=runs/train/<run>/checkpoints/last.pt data.dir=data/demos
checkpoint: null      # a training checkpoint (the HAE and projector are needed) or its run folder
data:                 # the dataset to read
  dir: null           # a DemoDataset folder; its held-out split is used
offsets: [4, 8, 12]   # a subset of the refinement offsets
stride: 16            # chunk starts every `stride` steps of each held-out episode
max_chunks: null      # cap on the number of chunks (null: all)
batch_size: 16        # chunks per forward pass (memory, not the result)
seed: 0               # the chunks' flow-matching noise
out_dir: null         # null: Hydra's run folder
