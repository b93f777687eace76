# Balanced three-head TPE pretraining loss [SPEC 2] (fields of retouch_rl.objectives.tpe_pretraining.TPEPretrainConfig):
# L = w_dist CE(distribution) + w_contact BCE(contact) + w_force (L_active + 0.5 L_magnitude + 0.25 L_inactive).
heads: three_head
theta_c: 0.5          # contact threshold of the targets and of the encoder's gate during pretraining
weight_distribution: 1.0
weight_contact: 0.5
weight_force: 1.0
balanced_force: true  # active and inactive patches normalized separately
weight_active: 1.0
weight_magnitude: 0.5
weight_inactive: 0.25
smooth_l1_beta: 1.0
head_hidden: 0        # hidden width of each head's MLP; 0 = the token width D
