# CPU default: the paper's AdamW + warmup + cosine shape with a from-scratch learning rate.
name: small
lr: 3.0e-4
lr_final: 3.0e-5
warmup_steps: 100
weight_decay: 1.0e-4
betas: [0.9, 0.95]
eps: 1.0e-8
grad_clip: 1.0        # max gradient norm, a finite number > 0 (there is no off)
