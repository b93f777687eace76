# retouch-rl model-info: parameter counts of a policy preset.
# Example: retouch-rl model-info model=paper variant=tactile_vla
defaults:
  - model: small      # tiny | small | paper
  - variant: full     # full | no_tpe | no_future_tactile | fixed_latents | pi0 | pi0_tactile | tactile_vla
  - _self_
