# Variant `tactile_vla`: Tactile-VLA: 10-frame history -> one prefix token, 16 auxiliary force queries.
# Its switches live in retouch_rl.modules.configuration.VARIANTS.
name: tactile_vla
