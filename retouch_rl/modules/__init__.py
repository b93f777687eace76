"""The ReTouch policy's modules, in the paper's order (docs/policy.md).

Tactile-Patch Encoder -> context backbone -> action experts (HAE and FAE are two ``ActionExpert``
instances) -> refinement operator -> ``ReTouchPolicy``, all configured by ``PolicyConfig``. The
TensorDict steps that ``full_pass`` and ``refine`` compose are in ``policy_steps.py``.
"""
from retouch_rl.modules.action_expert import ActionExpert
from retouch_rl.modules.configuration import VARIANTS, PolicyConfig
from retouch_rl.modules.context_backbone import ContextBackbone, ScratchContextBackbone
from retouch_rl.modules.policy import ReTouchPolicy, example_inputs
from retouch_rl.modules.policy_steps import ContextStep, ForesightStep, RefinementStep, tactile_step
from retouch_rl.modules.refinement import RefinementOperator, build_queries, refine_chunk
from retouch_rl.modules.tactile_encoder import TactilePatchEncoder, TPEConfig, tpe_module

__all__ = [
    "ActionExpert",
    "ContextBackbone",
    "ContextStep",
    "ForesightStep",
    "PolicyConfig",
    "RefinementOperator",
    "RefinementStep",
    "ReTouchPolicy",
    "ScratchContextBackbone",
    "TPEConfig",
    "TactilePatchEncoder",
    "VARIANTS",
    "build_queries",
    "example_inputs",
    "refine_chunk",
    "tactile_step",
    "tpe_module",
]
