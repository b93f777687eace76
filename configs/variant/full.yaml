# Variant `full`: ReTouch: TPE, foresight queries + HAE alignment, refinement.
# Its switches live in retouch_rl.modules.configuration.VARIANTS.
name: full
