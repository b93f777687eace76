# Variant `no_future_tactile`: w/o future tactile prediction: no queries, no alignment, updates kept.
# Its switches live in retouch_rl.modules.configuration.VARIANTS.
name: no_future_tactile
