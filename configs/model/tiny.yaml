# Policy size preset `tiny`: for tests (about 0.14M parameters, 32x32 images).
# Every field of retouch_rl.modules.configuration.PolicyConfig; a test checks it equals the preset.
name: tiny
views: [wrist, front, side]
image_size: 32
vision: patch        # patch | keypoints (conv stem + spatial-softmax keypoints)
patch_size: 16
keypoints: 16        # tokens per view with vision=keypoints
conv_channels: 64
actions: absolute    # absolute | delta (the chunk minus the chunk-start state, as the experts see it)
max_text_bytes: 32
text_patch: 4
num_tasks: 7
num_layers: 2
ctx_dim: 64
ctx_heads: 4
ctx_mlp: 128
head_dim: 16
kv_heads: 2
expert_dim: 32
expert_heads: 2
expert_mlp: 64
tpe_preset: tiny
theta_c: 1.0
flat_hidden: 32
align_layer: 1
projector_dim: 32
lambda_align: 0.1
aux_force_weight: 0.2
flow_steps: 10
time_beta: [1.5, 1.0]
time_min: 0.001
time_embed_dim: 16
norm_eps: 1.0e-06
