"""The bank kernel sets OpenMP's wait policy to passive before libgomp loads, unless the user set it."""

import os
import subprocess
import sys

CODE = "import os, llampc.adaptation.kernels as k; print(os.environ['OMP_WAIT_POLICY'])"


def run(env_policy):
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if env_policy is not None:
        env["OMP_WAIT_POLICY"] = env_policy
    return subprocess.run([sys.executable, "-c", CODE], env=env, capture_output=True, text=True,
                          check=True).stdout.strip()


def test_passive_by_default_and_the_users_choice_kept():
    assert run(None) == "PASSIVE"
    assert run("active") == "active"
