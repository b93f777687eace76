"""The DAgger label of one state: what the expert would do from it, in a calm copy of the simulation.

``expert_chunk(sim)`` deep-copies the simulation (model, data, task, sensor and disturbance state:
about 5 ms for BottleGrasp; the copy continues bit for bit as the original would), removes every
disturbance from the copy (``TactileHandSim.calm``: the task's pull, the pushes and friction drop,
a sensor fault) and runs the scripted expert in it for one chunk. The original is not touched.

Tactile targets, and why: ``tactile[0]`` is the frame the policy observes now, as in a
demonstration window (``tau[t:t+16]`` starts at the current frame); ``tactile[k]`` for k >= 1 is
the frame the *healthy* sensor reports after the expert's first k commands, in the calm copy. They
are what the HAE is trained to foresee: the touch that follows the expert's chunk. A fault or a
pull is not part of that future, because the expert's plan is the one without them, and a target
that kept a drifting finger's offset would teach the HAE to foresee the fault rather than the
contact.

Past a counterfactual episode end (the expert succeeded or failed inside the chunk) the last
command and frame repeat and ``mask`` is False there, as ``windows.py`` pads a demonstration.
"""
from __future__ import annotations

import copy

import numpy as np

from retouch_rl.schema import HORIZON, STATE_DIM


def expert_chunk(sim, horizon: int = HORIZON) -> dict[str, np.ndarray]:
    """``action`` (16, 18), ``tactile`` (16, 5, 120, 3) and ``mask`` (16,) bool: the expert's chunk
    from ``sim``'s current state, without its disturbances (module docstring)."""
    twin = copy.deepcopy(sim)
    twin.calm()
    actions = np.empty((horizon, STATE_DIM), np.float32)
    frames = np.empty((horizon, *sim.tactile.shape), np.float32)
    mask = np.zeros(horizon, bool)
    frames[0] = sim.tactile
    for k in range(horizon):
        if twin.termination is None:
            actions[k], mask[k] = twin.expert_action(), True
            if k + 1 < horizon:
                twin.step(actions[k])
                frames[k + 1] = twin.tactile
        else:  # the copy's episode ended with command k - 1: pad
            actions[k] = actions[k - 1] if k else sim.proprio
            if k + 1 < horizon:
                frames[k + 1] = frames[k]
    return {"action": actions, "tactile": frames, "mask": mask}
