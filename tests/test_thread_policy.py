"""OpenMP's wait policy is set before torch loads (benchmarks/bench_train_load.py shows why)."""
import os
import subprocess
import sys

PROBE = "import retouch_rl, os, torch; print(os.environ['OMP_WAIT_POLICY'])"


def _policy(env_value=None):
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if env_value is not None:
        env["OMP_WAIT_POLICY"] = env_value
    return subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True,
                          check=True).stdout.strip()


def test_importing_retouch_rl_makes_openmp_threads_sleep_and_keeps_a_users_choice():
    assert _policy() == "PASSIVE"
    assert _policy("ACTIVE") == "ACTIVE"
