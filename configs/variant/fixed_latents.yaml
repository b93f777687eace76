# Variant `fixed_latents`: w/o tactile-prediction refinement: offset-0 latents kept.
# Its switches live in retouch_rl.modules.configuration.VARIANTS.
name: fixed_latents
