# Variant `pi0`: pi0: no touch.
# Its switches live in retouch_rl.modules.configuration.VARIANTS.
name: pi0
