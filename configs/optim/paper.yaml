# The paper's optimizer [SPEC 6, App. A.4]: AdamW, clip 1.0, 1k warmup, cosine 2.5e-5 -> 2.5e-6.
# (The paper fine-tunes a pretrained pi0; from scratch on CPU use optim=small.)
name: paper
lr: 2.5e-5
lr_final: 2.5e-6
warmup_steps: 1000
weight_decay: 1.0e-4
betas: [0.9, 0.95]
eps: 1.0e-8
grad_clip: 1.0        # max gradient norm, a finite number > 0 (there is no off)
