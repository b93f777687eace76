"""OpenMP's barrier spin is bounded before torch loads (benchmarks/bench_train_load.py shows why)."""
import os
import subprocess
import sys

PROBE = "import retouch_rl, os, torch; print(os.environ.get('OMP_WAIT_POLICY'), os.environ.get('GOMP_SPINCOUNT'))"


def _env_after_import(**given):
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    env.update(given)
    return subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True,
                          check=True).stdout.split()


def test_importing_retouch_rl_bounds_the_openmp_spin_and_keeps_a_users_choice():
    assert _env_after_import() == ["None", "2000"]
    assert _env_after_import(GOMP_SPINCOUNT="50") == ["None", "50"]
    assert _env_after_import(OMP_WAIT_POLICY="PASSIVE") == ["PASSIVE", "None"]  # a policy the user chose wins
