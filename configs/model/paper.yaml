# Policy size preset `paper`: pi0's shapes. A 2048-wide 18-layer context (PaliGemma-like), 1024-wide
# 18-layer experts with 8 heads, alignment at layer 12, projector 1024->1024->1024, TPE 8->256->1024.
# Every field of retouch_rl.modules.configuration.PolicyConfig; a test checks it equals the preset.
name: paper
views: [wrist, front, side]
image_size: 224
vision: patch        # patch | keypoints (conv stem + spatial-softmax keypoints)
patch_size: 14
keypoints: 16        # tokens per view with vision=keypoints
conv_channels: 64
actions: absolute    # absolute | delta (the chunk minus the chunk-start state, as the experts see it)
max_text_bytes: 192
text_patch: 4
num_tasks: 7
num_layers: 18
ctx_dim: 2048
ctx_heads: 8
ctx_mlp: 16384
head_dim: 256
kv_heads: 1
expert_dim: 1024
expert_heads: 8
expert_mlp: 4096
tpe_preset: paper
theta_c: 1.0
flat_hidden: 1024
align_layer: 12
projector_dim: 1024
lambda_align: 0.1
aux_force_weight: 0.2
flow_steps: 10
time_beta: [1.5, 1.0]
time_min: 0.001
time_embed_dim: 1024
norm_eps: 1.0e-06
