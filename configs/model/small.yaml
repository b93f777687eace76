# Policy size preset `small`: the CPU default. A heavy context (384 wide, 3 x 144 image patches)
# and a light expert (128 wide), so a cached refinement costs about 1/5 of a full pass.
# Every field of retouch_rl.modules.configuration.PolicyConfig; a test checks it equals the preset.
name: small
views: [wrist, front, side]
image_size: 96
vision: patch        # patch | keypoints (conv stem + spatial-softmax keypoints)
patch_size: 8
keypoints: 16        # tokens per view with vision=keypoints
conv_channels: 64
actions: delta       # absolute | delta (the chunk minus the chunk-start state, as the experts see it)
max_text_bytes: 64
text_patch: 4
num_tasks: 7
num_layers: 4
ctx_dim: 384
ctx_heads: 12
ctx_mlp: 1536
head_dim: 32
kv_heads: 2
expert_dim: 128
expert_heads: 4
expert_mlp: 256
tpe_preset: small
theta_c: 1.0
flat_hidden: 128
align_layer: 3
projector_dim: 128
lambda_align: 0.1
aux_force_weight: 0.2
flow_steps: 10
time_beta: [1.5, 1.0]
time_min: 0.001
time_embed_dim: 64
norm_eps: 1.0e-06
