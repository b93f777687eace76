"""The multi-rate policy under TorchRL 0.14's collectors: 1 and 2 workers, loopback, weight sync, crashes."""
import importlib.util
import os
import signal
import time

import pytest
import torch

from retouch_rl.collectors.builders import CollectorConfig, EnvConfig, WorkerCollector, WorkerCrash, make_collector
from retouch_rl.collectors.latency import LatencyConfig
from retouch_rl.collectors.multirate_policy import MultiRatePolicy
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy
from retouch_rl.schema import HORIZON, Keys

ENV = EnvConfig(task="ButtonPress", render=True, image_size=32)


def multirate(seed=0):
    torch.manual_seed(seed)
    return MultiRatePolicy(ReTouchPolicy(PolicyConfig.preset("tiny")).eval(), "blocking",
                           latency=LatencyConfig.preset("paper"))


def collect(kind, workers, batches, frames, after_first=None):
    policy = multirate()
    c = make_collector(CollectorConfig(kind=kind, num_workers=workers, frames_per_batch=frames,
                                       total_frames=frames * batches), ENV, policy)
    out = []
    try:
        for i, batch in enumerate(c):
            out.append(batch.clone())
            if i == 0 and after_first is not None:
                after_first(policy, c)
    finally:
        c.shutdown()
    return out


def test_single_collector_runs_the_multirate_policy_with_primed_state():
    (batch,) = collect("single", 1, 1, 24)
    assert batch.batch_size == (24,)
    assert batch[Keys.PHASE][:8].tolist() == [0, 0, 0, 1, 2, 3, 4, 4]  # 3-step full pass, 1-step refine
    assert batch[Keys.CHUNK].shape == (24, HORIZON, 18)
    assert ("next", Keys.PROPRIO) in batch.keys(True) and ("next", Keys.POLICY) not in batch.keys(True)  # state, once


def make_chunks_constant(policy, collector):
    """A weight update the workers can be seen to receive: every chunk becomes 0.3 rad."""
    policy.policy.action_mean.fill_(0.3)
    policy.policy.action_std.fill_(1e-6)
    collector.sync_weights()


def test_two_worker_sync_collector_syncs_weights_and_names_a_killed_worker():
    policy = multirate()
    c = make_collector(CollectorConfig(kind="multi_sync", num_workers=2, frames_per_batch=52, seed=7), ENV, policy)
    try:
        it = iter(c)
        first = next(it).clone()
        assert first.batch_size == (2, 26)
        assert not torch.allclose(first[Keys.CHUNK][:, -1], torch.full((2, HORIZON, 18), 0.3), atol=1e-3)
        make_chunks_constant(policy, c)
        last = next(it)
        # 26 steps after the update (a blocking chunk takes 22) each worker has a chunk from the new weights
        torch.testing.assert_close(last[Keys.CHUNK][:, -1], torch.full((2, HORIZON, 18), 0.3), atol=1e-3, rtol=0)
        os.kill(c.procs[1].pid, signal.SIGKILL)  # a hard crash of worker 1
        start = time.monotonic()
        with pytest.raises(WorkerCrash, match=r"worker 1 \(env seed 8\) crashed"):
            next(it)
        assert time.monotonic() - start < 30
    finally:
        c.shutdown()


@pytest.mark.slow
def test_two_worker_async_collector_yields_one_worker_batches():
    batches = collect("multi_async", 2, 2, 20)
    assert all(b.batch_size == (20,) for b in batches)
    assert batches[0][Keys.PHASE][:4].tolist() == [0, 0, 0, 1]


def test_distributed_collector_on_loopback_syncs_weights():
    first, last = collect("distributed", 2, 2, 52, after_first=make_chunks_constant)
    assert first.batch_size == (2, 26)
    torch.testing.assert_close(last[Keys.CHUNK][:, -1], torch.full((2, HORIZON, 18), 0.3), atol=1e-3, rtol=0)


def test_ray_collector_on_a_local_cluster():  # Ray comes with the dev extra
    first, *_ = collect("ray", 2, 2, 40)
    assert first.numel() == 40 and (Keys.POLICY, "phase") in first.keys(True)


def test_worker_crash_names_the_worker_and_its_seed_instead_of_hanging():
    policy = multirate()
    start = time.monotonic()
    with pytest.raises(WorkerCrash, match=r"worker 0 \(env seed 10\) crashed.*not_a_setting"):
        c = make_collector(CollectorConfig(kind="multi_sync", num_workers=2, frames_per_batch=20, seed=10),
                           EnvConfig(task="ButtonPress", setting="not_a_setting"), policy)
        c.shutdown()
    assert time.monotonic() - start < 60


def test_collector_config_rejects_bad_values():
    with pytest.raises(ValueError, match="collector.kind"):
        CollectorConfig(kind="threads")
    with pytest.raises(ValueError, match="collector.num_workers"):
        CollectorConfig(kind="single", num_workers=2)
    with pytest.raises(ValueError, match="kind=single"):
        CollectorConfig(kind="multi_sync", num_workers=1)


def test_a_crash_found_while_torchrl_cannot_close_the_others_still_names_the_dead_worker():
    """TorchRL stops the live workers and closes them after 0.1 s; on a loaded machine that close
    raises "still running" with no worker named: the processes themselves say which one died."""
    import multiprocessing
    from types import SimpleNamespace

    ctx = multiprocessing.get_context("fork")
    procs = [ctx.Process(target=time.sleep, args=(30,)) for _ in range(2)]
    for p in procs:
        p.start()
    try:
        os.kill(procs[1].pid, signal.SIGKILL)
        procs[1].join(5)
        wc = WorkerCollector(lambda: SimpleNamespace(procs=procs), seeds=[7, 8], kind="multi_sync")
        race = ValueError("Cannot close a process while it is still running. You should first call join() or terminate().")
        assert "worker 1 (env seed 8) crashed" in str(wc._crash(race))
        procs[1].close()  # what TorchRL does to the workers it stops: a closed one is skipped
        assert wc._crash(race) is None  # nothing dead is left to name: the error is not a worker's
    finally:
        procs[0].kill()
        procs[0].join(5)


@pytest.mark.parametrize("kind", ["distributed", "ray"])
def test_distributed_and_ray_refuse_the_endless_default_instead_of_yielding_no_batch(kind):
    """TorchRL's distributed and Ray collectors loop while collected < total_frames: -1 gave 0 batches."""
    with pytest.raises(ValueError, match=rf"collector.total_frames: kind={kind} needs a finite total_frames") as err:
        CollectorConfig(kind=kind, num_workers=2, frames_per_batch=40)
    assert "\n" not in str(err.value)
    assert CollectorConfig(kind=kind, num_workers=2, frames_per_batch=40, total_frames=80).total_frames == 80


UNGUARDED = """
from retouch_rl.collectors.builders import CollectorConfig, EnvConfig, make_collector
from retouch_rl.envs import expert_policy

c = make_collector(CollectorConfig(kind="multi_sync", num_workers=2, frames_per_batch=20),
                   EnvConfig(task="ButtonPress", render=False, expert_labels=True), expert_policy())
"""


def test_a_script_without_a_main_guard_fails_at_once_naming_the_guard(tmp_path):
    """Spawned workers re-import the main script: unguarded, each one failed in its bootstrap and the
    parent waited about 170 s. Now the parent refuses before any worker starts."""
    import subprocess
    import sys

    script = tmp_path / "my_collect.py"
    script.write_text(UNGUARDED)
    start = time.monotonic()
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    assert time.monotonic() - start < 60
    assert run.returncode == 1
    last = run.stderr.strip().splitlines()[-1]
    assert last.startswith("ValueError: make_collector: ") and f"{script}:5 starts multi_sync" in last
    assert 'if __name__ == "__main__":' in last


def test_the_guard_check_reads_where_the_main_module_starts_the_workers():
    from retouch_rl.collectors.builders import line_is_guarded

    src = 'import x\nrun()\nif __name__ == "__main__":\n    try:\n        run()\n    finally:\n        pass\n'
    assert not line_is_guarded(src, 2) and line_is_guarded(src, 5)
    assert line_is_guarded("if '__main__' == __name__:\n    run()\n", 2)
    assert not line_is_guarded("if __name__ != '__main__':\n    run()\n", 2)
    assert not line_is_guarded("if __name__ == '__main__':\n    pass\nelse:\n    run()\n", 4)


def test_every_step_names_its_worker_so_async_batches_split_by_worker():
    """multi_async yields one worker's batch at a time, with no row to tell which: the worker entry does."""
    from retouch_rl.collectors.builders import segments
    from retouch_rl.envs import expert_policy

    c = make_collector(CollectorConfig(kind="multi_async", num_workers=2, frames_per_batch=10, total_frames=60),
                       EnvConfig(task="ButtonPress", render=False, expert_labels=True), expert_policy())
    try:
        seen = {w for batch in c for w, _, _ in segments(batch)}
    finally:
        c.shutdown()
    assert seen == {0, 1}


def test_ray_without_ray_installed_is_a_one_line_error_before_anything_starts(monkeypatch):
    from retouch_rl.collectors import builders

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a))
    with pytest.raises(ValueError, match=r"collector: ray needs Ray.*pip install 'retouch-rl\[distributed\]'"):
        builders.resolve_collector("ray", 2)
    with pytest.raises(ValueError, match=r"collector.kind: ray needs Ray"):
        CollectorConfig(kind="ray", num_workers=2, frames_per_batch=40, total_frames=80)
