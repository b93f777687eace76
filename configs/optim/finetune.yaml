# DAgger rounds: a short finetune of a trained policy, at a third of the small preset's peak rate
# with a short warmup (fresh AdamW moments each round would otherwise jolt the weights).
name: finetune
lr: 1.0e-4
lr_final: 1.0e-5
warmup_steps: 20
weight_decay: 1.0e-4
betas: [0.9, 0.95]
eps: 1.0e-8
grad_clip: 1.0        # max gradient norm, a finite number > 0 (there is no off)
