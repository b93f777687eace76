"""``--baseline <git ref>`` for the benchmark scripts: the same measurement of another commit's
package, in the same invocation.

The ref's ``retouch_rl`` package is exported with ``git archive`` into a temporary folder (git state
is not touched), and the benchmark script reruns itself in fresh interpreters with ``PYTHONPATH``
pointing at that folder or at this tree, alternating blocks of each, so load on the machine lands
on both alike. Each subprocess prints its raw figures as one JSON line, with the path of the
package it imported (checked, so an installed copy cannot stand in for the baseline).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@contextmanager
def exported(ref: str) -> Iterator[Path]:
    """A temporary folder holding ``ref``'s ``retouch_rl`` package."""
    with tempfile.TemporaryDirectory() as tmp:
        archive = subprocess.run(["git", "-C", str(REPO), "archive", ref, "retouch_rl"], check=True,
                                 capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
        yield Path(tmp)


def run_json(script: str, tree: Path, args: list[str]) -> dict:
    """``python script *args`` against the package in ``tree``; its last stdout line, parsed."""
    done = subprocess.run([sys.executable, script, *args], env={**os.environ, "PYTHONPATH": str(tree)}, cwd=tree,
                          capture_output=True, text=True, check=True)
    out = json.loads(done.stdout.strip().splitlines()[-1])
    if Path(out["package"]).resolve() != (tree / "retouch_rl").resolve():
        raise RuntimeError(f"--baseline: the subprocess imported {out['package']}, not the package in {tree}")
    return out


def alternate(script: str, ref: str, args: list[str], blocks: int) -> tuple[list[dict], list[dict]]:
    """``blocks`` runs of ``script`` on this tree and on ``ref``, alternating: ``(now, before)``."""
    now, before = [], []
    with exported(ref) as base:
        for _ in range(blocks):
            before.append(run_json(script, base, args))
            now.append(run_json(script, REPO, args))
    return now, before


def package_path() -> str:
    """Where this interpreter's ``retouch_rl`` comes from (for ``run_json``'s check)."""
    import retouch_rl

    return str(Path(retouch_rl.__file__).parent)
