# retouch-rl model-info: parameter counts of a policy preset.
# Example: retouch-rl model-info model=paper variant=tactile_vla
#          retouch-rl model-info policy=vitacformer model=small
defaults:
  - model: small      # tiny | small | paper
  - variant: full     # full | no_tpe | no_future_tactile | fixed_latents | pi0 | pi0_tactile | tactile_vla
  - _self_
policy: retouch       # retouch | vitacformer | rdp (its preset of the same name; variant is ReTouch's)
