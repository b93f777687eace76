# Tests: a few warmup steps and a high rate so losses visibly fall in tens of steps.
name: tiny
lr: 3.0e-3
lr_final: 3.0e-4
warmup_steps: 5
weight_decay: 0.0
betas: [0.9, 0.95]
eps: 1.0e-8
grad_clip: 1.0        # max gradient norm, a finite number > 0 (there is no off)
