"""Fuzzing the training side's files the way a careless or hostile user would: truncation at random
offsets, random byte flips and crafted pickles on ``last.pt``, ``best.pt``, an export's
``model.safetensors`` and ``config.json``, and the stage-1 ``encoder.safetensors``, through every
load API. Each damaged file is refused by a ``ValueError`` naming it, or loads content identical
to the undamaged file's (a flip in bytes the decoder never reads); the crafted pickle never runs;
no load changes any file. Seeded and small: part of the default run."""
from __future__ import annotations

import hashlib
import json
import pickle
import random
import shutil
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module
from safetensors import safe_open

from retouch_rl.collectors.evaluation import EvalPlan, evaluate_checkpoint
from retouch_rl.collectors.policy_loading import load_policy
from retouch_rl.data.synthetic import write_synthetic_dataset
from retouch_rl.integrity import tree_digest
from retouch_rl.modules.action_expert import tpe_config
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.policy import ReTouchPolicy
from retouch_rl.objectives.tpe_pretraining import TPEPretrainLoss
from retouch_rl.recipes import train
from retouch_rl.training.checkpoint import load_checkpoint

TRAIN = ["model=tiny", "optim=tiny", "logger=csv", "device=cpu", "num_threads=1", "batch_size=4", "steps=4",
         "log_every=1", "ckpt_every=2", "eval_every=2", "eval_batches=1", "freeze_tpe_steps=0", "progress=false"]
SEED, CUTS, FLIPS = 19, 3, 4
MARKER = "FUZZ_PICKLE_RAN"


class Payload:
    """Unpickling this creates the marker file: no load may ever do it."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def config(data, out, *overrides):
    with initialize_config_module("retouch_rl.configs", version_base="1.3"):
        return compose("train", overrides=[*TRAIN, f"data.dir={data}", f"out_dir={out}", *overrides])


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    data = root / "demos"
    dataset = write_synthetic_dataset(data, num_episodes=8, min_length=20, max_length=30, image_size=32, seed=0)
    train.main(config(data, root / "run"))
    loss = TPEPretrainLoss.build(tpe_config(PolicyConfig.preset("tiny")), layout=dataset.layout)
    loss.export_encoder(root / "encoder.safetensors")
    return root


def mutations(blob: bytes, marker: Path, kind: str):
    """``(label, damaged bytes)``: truncations, single-byte flips, and a crafted pickle."""
    rng = random.Random(f"{SEED}-{kind}-{len(blob)}")
    for _ in range(CUTS):
        cut = rng.randrange(0, len(blob))
        yield f"cut@{cut}", blob[:cut]
    for _ in range(FLIPS):
        at = rng.randrange(0, len(blob))
        flipped = bytearray(blob)
        flipped[at] ^= rng.randrange(1, 256)
        yield f"flip@{at}", bytes(flipped)
    if kind == "pt":
        import io

        buf = io.BytesIO()
        torch.save({"version": 2, "model": Payload(marker), "model_config": {}}, buf)
        yield "pickle", buf.getvalue()
    else:
        yield "pickle", pickle.dumps(Payload(marker))


def digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def same_checkpoint(damaged: Path, original: Path) -> bool:
    try:
        a = torch.load(damaged, weights_only=True)
    except Exception:
        return False
    return tree_digest(a) == tree_digest(torch.load(original, weights_only=True))


def same_safetensors(damaged: Path, original: Path) -> bool:
    def read(p):
        with safe_open(str(p), framework="pt") as fh:
            return {"meta": fh.metadata(), "tensors": {k: fh.get_tensor(k) for k in fh.keys()}}
    try:
        a = read(damaged)
    except Exception:
        return False
    return tree_digest(a) == tree_digest(read(original))


def same_json(damaged: Path, original: Path) -> bool:
    try:
        return json.loads(damaged.read_text()) == json.loads(original.read_text())
    except Exception:
        return False


def check(load, damaged: Path, same: bool, case: str, sandbox: Path) -> None:
    """``load()`` refuses the damaged file by name, or (bytes it never reads) loads it unchanged."""
    before = digest(sandbox)
    try:
        load()
    except ValueError as e:
        message = str(e)
        assert damaged.name in message and "\n" not in message, (case, message)
    else:
        assert same, f"{case}: damaged content loaded silently"
    assert digest(sandbox) == before, f"{case}: a load changed a file"
    assert not list(sandbox.rglob(MARKER)) and not Path(MARKER).exists(), f"{case}: the crafted pickle ran"


def plan(out: Path) -> EvalPlan:
    return EvalPlan(plan={"standard": ["ButtonPress"]}, rollouts=1, image_size=32, videos=0, max_steps=2, out_dir=out)


@pytest.mark.parametrize("name", ["last.pt", "best.pt"])
def test_damaged_training_checkpoints_are_refused_by_every_loader(world, tmp_path, monkeypatch, name):
    monkeypatch.chdir(tmp_path)
    original = world / "run" / "checkpoints" / name
    marker = tmp_path / MARKER
    for label, blob in mutations(original.read_bytes(), marker, "pt"):
        case = f"{name} {label}"
        run = tmp_path / label / "run"
        shutil.copytree(world / "run", run)
        damaged = run / "checkpoints" / name
        damaged.write_bytes(blob)
        same = same_checkpoint(damaged, original)
        check(lambda: load_checkpoint(damaged), damaged, same, case, tmp_path)
        check(lambda: load_policy(damaged), damaged, same, case, tmp_path)
        if not same:  # an undamaged file would go on to roll out
            check(lambda: evaluate_checkpoint(str(damaged), "blocking", plan(tmp_path / "eval"), "zero", 0, "f"),
                  damaged, same, case, tmp_path)
        if name == "last.pt" and not same:  # the train recipe's resume
            check(lambda: train.main(config(world / "demos", run, "resume=true")), damaged, same, case, tmp_path)
        shutil.rmtree(tmp_path / label)


@pytest.mark.parametrize("name", ["model.safetensors", "config.json"])
def test_damaged_exports_are_refused_by_every_loader(world, tmp_path, monkeypatch, name):
    monkeypatch.chdir(tmp_path)
    original = world / "run" / "policy.safetensors" / name
    marker = tmp_path / MARKER
    for label, blob in mutations(original.read_bytes(), marker, name.rsplit(".", 1)[1]):
        case = f"{name} {label}"
        export = tmp_path / label / "policy.safetensors"
        shutil.copytree(original.parent, export)
        damaged = export / name
        damaged.write_bytes(blob)
        same = (same_safetensors if name.endswith(".safetensors") else same_json)(damaged, original)
        check(lambda: ReTouchPolicy.load_deployable(export), damaged, same, case, tmp_path)
        check(lambda: load_policy(export), damaged, same, case, tmp_path)
        if not same:
            check(lambda: evaluate_checkpoint(str(export), "blocking", plan(tmp_path / "eval"), "zero", 0, "f"),
                  damaged, same, case, tmp_path)
        shutil.rmtree(tmp_path / label)


def test_damaged_stage1_encoders_are_refused_by_every_loader(world, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    original = world / "encoder.safetensors"
    marker = tmp_path / MARKER
    for label, blob in mutations(original.read_bytes(), marker, "safetensors"):
        case = f"encoder {label}"
        damaged = tmp_path / label / "encoder.safetensors"
        damaged.parent.mkdir()
        damaged.write_bytes(blob)
        same = same_safetensors(damaged, original)
        policy = ReTouchPolicy(PolicyConfig.preset("tiny"))
        check(lambda: policy.load_pretrained_tpe(damaged), damaged, same, case, tmp_path)
        if not same:  # the train recipe's tpe_init
            check(lambda: train.main(config(world / "demos", tmp_path / label / "run", f"tpe_init={damaged}")),
                  damaged, same, case, tmp_path)
            assert not (tmp_path / label / "run").exists(), case
        shutil.rmtree(tmp_path / label)


def test_the_undamaged_files_load(world):
    """The control: every file the fuzzing damages loads as written."""
    assert load_checkpoint(world / "run" / "checkpoints" / "last.pt")["step"] == 4
    assert load_policy(world / "run").cfg.name == "tiny"
    ReTouchPolicy.load_deployable(world / "run" / "policy.safetensors")
    ReTouchPolicy(PolicyConfig.preset("tiny")).load_pretrained_tpe(world / "encoder.safetensors")
