"""The scripted experts are closed-loop: they finish a task from the states a noisy learner reaches."""
import numpy as np
import pytest

from retouch_rl.envs.sim import TactileHandSim


def _noisy_episode(sim: TactileHandSim, seed: int, rng: np.random.Generator) -> bool:
    """One expert episode with 30 % of its executed commands perturbed (arm N(0, 0.01 rad), hand
    N(0, 0.1 rad)), as DAgger's early, noisy learner would; whether it ended in success."""
    sim.reset(seed)
    while sim.termination is None:
        a = sim.expert_action().astype(np.float64)
        if rng.random() < 0.3:
            a += np.concatenate([rng.normal(0, 0.01, 6), rng.normal(0, 0.1, 12)])
        sim.step(a)
    return sim.termination == "success"


# The pinch tasks (BottleGrasp, CobGrasp, PipettePress) are left out: their force windows are
# 0.5-2 N wide and a 0.1 rad jolt of a soft pinch servo is about as large (module docstrings).
@pytest.mark.parametrize("task, seed", [("ButtonPress", 5), ("CabinetRetrieval", 3), ("LiquidTransfer", 3)])
def test_the_expert_succeeds_under_execution_noise(task, seed):
    assert _noisy_episode(TactileHandSim(task), seed, np.random.default_rng(0))


@pytest.mark.slow
@pytest.mark.parametrize("task, episodes, min_wins", [("ButtonPress", 20, 15), ("SpongeWipe", 12, 7),
                                                      ("CabinetRetrieval", 10, 8), ("LiquidTransfer", 10, 8)])
def test_the_expert_succeeds_under_execution_noise_on_most_seeds(task, episodes, min_wins):
    sim = TactileHandSim(task)
    wins = sum(_noisy_episode(sim, seed, np.random.default_rng(seed)) for seed in range(episodes))
    print(f"{task} under execution noise: {wins}/{episodes}")
    assert wins >= min_wins


@pytest.mark.parametrize("task, seed, turn, until_touch", [
    ("SpongeWipe", 7, 40, False),
    # The pinch tasks' force windows are 0.5-2 N wide, and a 0.1 rad jolt of a soft pinch servo is
    # about as large: a learner that pinches noisily crushes the object, which no expert can undo.
    # Their learner acts noisily until the pads first touch, leaving the expert off its own approach.
    ("CobGrasp", 1, 40, True), ("PipettePress", 8, 20, True), ("BottleGrasp", 3, 40, True),
])
def test_the_expert_finishes_after_a_noisy_learners_turns(task, seed, turn, until_touch):
    """DAgger: the learner acts in alternate ``turn``-step spans (here the expert's action plus
    noise), the expert in the others; the expert completes from whatever states the learner leaves."""
    sim = TactileHandSim(task)
    sim.reset(seed)
    rng = np.random.default_rng(0)
    while sim.termination is None:
        a = sim.expert_action().astype(np.float64)
        learner = (sim.steps // turn) % 2 == 1 and sim.steps < 600
        if learner and not (until_touch and np.abs(sim.true_tactile).max() > 0):
            a += np.concatenate([rng.normal(0, 0.005, 6), rng.normal(0, 0.1, 12)])
        sim.step(a)
    assert sim.termination == "success" and sim.status.credit == 1.0
