# The quickstart's short run (about 1.4k steps): the small preset's shape at twice its peak rate,
# which halved the final flow-matching loss of a 1.5k-step ButtonPress run (0.031 vs 0.062).
name: quickstart
lr: 6.0e-4
lr_final: 6.0e-5
warmup_steps: 100
weight_decay: 1.0e-4
betas: [0.9, 0.95]
eps: 1.0e-8
grad_clip: 1.0        # max gradient norm, a finite number > 0 (there is no off)
