"""``retouch-rl serve`` and ``retouch-rl run-robot`` end to end through the CLI, at tiny size."""
import json
import threading
import time

import pytest
import torch

from retouch_rl.cli import main
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy
from retouch_rl.runtime import PolicyClient, PolicyServer


@pytest.fixture(autouse=True)
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    torch.manual_seed(0)
    policy = ReTouchPolicy(PolicyConfig.preset("tiny")).eval()
    return policy, policy.export_deployable(tmp_path_factory.mktemp("export") / "policy.safetensors")


def wrote(capsys, recipe: str) -> str:
    out = capsys.readouterr().out
    return next(line for line in out.splitlines() if line.startswith(f"retouch-rl {recipe}: wrote ")).split("wrote ")[1]


def check_run(folder, ticks):
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["ticks"] == ticks and summary["full_calls"] >= 1 and summary["control_hz"] == 50
    for key in ("deadline_misses", "full_p50_ms", "full_p99_ms", "refine_p99_ms", "jitter_p99_ms", "episode_scores"):
        assert key in summary, key
    chunks = [json.loads(line) for line in (folder / "latency.jsonl").read_text().splitlines()]
    assert chunks and chunks[0]["calls"][0]["kind"] == "full" and chunks[0]["calls"][0]["land_tick"] == 3
    assert "| deadline misses" in (folder / "summary.md").read_text() and (folder / "config.yaml").is_file()
    return summary


def test_run_robot_with_a_local_checkpoint_writes_the_latency_log_and_summary(export, tmp_path, capsys):
    _, path = export
    args = ["run-robot", "robot=sim", f"checkpoint={path}", "task=ButtonPress", "seconds=0.5", "lockstep=true"]
    assert main(args) == 0
    folder = tmp_path / wrote(capsys, "run-robot")
    assert folder.parent.parent == tmp_path / "runs" / "run_robot"  # Hydra's run folder
    check_run(folder, 25)


def test_run_robot_through_a_server_on_loopback(export, tmp_path, capsys):
    policy, _ = export
    with PolicyServer(policy) as server:
        args = ["run-robot", f"server={server.url}", "seconds=0.5", f"out_dir={tmp_path / 'remote'}",
                "latency.mode=measured", "schedule=nonblocking"]
        assert main(args) == 0
        assert wrote(capsys, "run-robot") == str(tmp_path / "remote")
        summary = json.loads((tmp_path / "remote" / "summary.json").read_text())
        assert summary["ticks"] == 25 and summary["full_calls"] >= 1 and server.requests["served"] >= 1


def test_serve_recipe_serves_until_its_time_is_up(export, tmp_path, capsys):
    _, path = export
    out = tmp_path / "served"
    codes = []
    thread = threading.Thread(target=lambda: codes.append(main(["serve", f"checkpoint={path}", "port=0", "seconds=4",
                                                                f"out_dir={out}"])))
    thread.start()
    deadline = time.monotonic() + 60
    while not (out / "server.json").is_file() and time.monotonic() < deadline:
        time.sleep(0.05)
    info = json.loads((out / "server.json").read_text())
    with PolicyClient(info["url"]) as client:
        assert client.metadata["variant"] == "full" and info["metadata"]["image_size"] == 32
    thread.join()
    assert codes == [0] and wrote(capsys, "serve") == str(out)
    final = json.loads((out / "server.json").read_text())
    assert final["state"] == "stopped" and final["requests"]["connections"] == 1


def test_serve_on_a_taken_port_is_one_line_with_exit_2_and_writes_nothing(export, tmp_path, capsys):
    policy, path = export
    with PolicyServer(policy) as taken:
        assert main(["serve", f"checkpoint={path}", f"port={taken.port}", f"out_dir={tmp_path / 'no'}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"port: cannot serve on 127.0.0.1:{taken.port}" in err[0], err
    assert not (tmp_path / "no").exists()


@pytest.mark.parametrize("args, message", [
    (["run-robot", "robot=real", "checkpoint=x"], "robot: expected one of sim, got 'real'"),
    (["run-robot"], "checkpoint: give exactly one of checkpoint="),
    (["run-robot", "checkpoint=x", "server=ws://127.0.0.1:1"], "checkpoint: give exactly one of checkpoint="),
    (["run-robot", "server=http://127.0.0.1:1"], "server: expected a ws://host:port url"),
    (["run-robot", "checkpoint=x", "seconds=0"], "seconds: expected a finite number in (0.0, inf)"),
    (["run-robot", "checkpoint=x", "task=NoSuchTask"], "task: unknown task 'NoSuchTask'"),
    (["run-robot", "checkpoint=x", "schedule=fast"], "schedule: unknown schedule 'fast'"),
    (["run-robot", "checkpoint=x", "offsets=[4,20]"], "schedule.offsets: expected strictly increasing"),
    (["run-robot", "checkpoint=x", "latency.mode=guess"], "latency.mode: expected one of fixed, measured"),
    (["run-robot", "checkpoint=x", "latency.preset=null", "latency.full_ms=-1"], "latency.full_ms: expected a finite"),
    (["run-robot", "checkpoint=does/not/exist"], "checkpoint: 'does/not/exist' does not exist"),
    (["run-robot", "server=ws://127.0.0.1:9", "connect_timeout=0.2"], "server: nothing listens on ws://127.0.0.1:9"),
    (["serve"], "checkpoint: required"),
    (["serve", "checkpoint=x", "port=70000"], "port: expected an integer in [0, 65535]"),
    (["serve", "checkpoint=x", "max_message_mb=0"], "max_message_mb: expected a finite number in (0.0, inf)"),
    (["serve", "checkpoint=x", "device=tpu"], "device: expected cpu, cuda or cuda:<index>, got 'tpu'"),
])
def test_bad_runtime_input_is_one_line_with_exit_2(args, message, capsys):
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
