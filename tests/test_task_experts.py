"""The scripted experts are closed-loop: they finish a task from the states a noisy learner reaches."""
import numpy as np
import pytest

from retouch_rl.envs.sim import TactileHandSim


@pytest.mark.parametrize("task, seed", [("BottleGrasp", 3), ("ButtonPress", 5), ("CabinetRetrieval", 3),
                                        ("LiquidTransfer", 3)])
def test_the_expert_succeeds_under_execution_noise(task, seed):
    """DAgger-style: 30 % of the executed commands are perturbed (arm 0.01 rad, hand 0.1 rad)."""
    s = TactileHandSim(task)
    s.reset(seed)
    rng = np.random.default_rng(0)
    while s.termination is None:
        a = s.expert_action().astype(np.float64)
        if rng.random() < 0.3:
            a[:6] += rng.normal(0, 0.01, 6)
            a[6:] += rng.normal(0, 0.1, 12)
        s.step(a)
    assert s.status.credit == 1.0


@pytest.mark.parametrize("task, seed, turn", [("CobGrasp", 9, 40), ("PipettePress", 8, 20), ("SpongeWipe", 7, 40)])
def test_the_expert_finishes_after_a_noisy_learners_turns(task, seed, turn):
    """DAgger: the learner acts in alternate ``turn``-step spans (here the expert's action plus
    noise), the expert in the others; the expert completes from whatever states the learner leaves."""
    sim = TactileHandSim(task)
    sim.reset(seed)
    rng = np.random.default_rng(0)
    while sim.termination is None:
        a = sim.expert_action().astype(np.float64)
        if (sim.steps // turn) % 2 == 1 and sim.steps < 600:
            a += np.concatenate([rng.normal(0, 0.005, 6), rng.normal(0, 0.1, 12)])
        sim.step(a)
    assert sim.termination == "success" and sim.status.credit == 1.0
