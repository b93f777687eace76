# Variant `pi0_tactile`: pi0 + tactile: current frame in the state.
# Its switches live in retouch_rl.modules.configuration.VARIANTS.
name: pi0_tactile
