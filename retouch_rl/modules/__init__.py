"""The ReTouch policy's modules, in the paper's order (docs/policy.md).

Tactile-Patch Encoder -> context backbone -> action experts (HAE and FAE are two ``ActionExpert``
instances) -> refinement operator -> ``ReTouchPolicy``, all configured by ``PolicyConfig``.
"""
from retouch_rl.modules.configuration import VARIANTS, PolicyConfig
from retouch_rl.modules.tactile_encoder import TactilePatchEncoder, TPEConfig, tpe_module
from retouch_rl.modules.context_backbone import ContextBackbone, ScratchContextBackbone
from retouch_rl.modules.action_expert import ActionExpert
from retouch_rl.modules.refinement import RefinementOperator, build_queries, refine_chunk
from retouch_rl.modules.policy import ReTouchPolicy, example_inputs

__all__ = [
    "ActionExpert",
    "ContextBackbone",
    "PolicyConfig",
    "RefinementOperator",
    "ReTouchPolicy",
    "ScratchContextBackbone",
    "TPEConfig",
    "TactilePatchEncoder",
    "VARIANTS",
    "build_queries",
    "example_inputs",
    "refine_chunk",
    "tpe_module",
]
