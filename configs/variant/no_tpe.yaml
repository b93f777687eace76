# Variant `no_tpe`: w/o Tactile-Patch Encoder: flattened taxels -> MLP.
# Its switches live in retouch_rl.modules.configuration.VARIANTS.
name: no_tpe
