# Single-head (force only) TPE pretraining loss, the ablation of the paper's App. C.2:
# one Smooth-L1 over every patch's contact-gated mean force; contact and distribution are derived from it.
heads: single_head
theta_c: 0.5
weight_distribution: 0.0
weight_contact: 0.0
weight_force: 1.0
balanced_force: false
weight_active: 1.0
weight_magnitude: 0.5
weight_inactive: 0.25
smooth_l1_beta: 1.0
head_hidden: 0
