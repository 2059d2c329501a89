"""The high-fidelity experiment's grid (issue 16): now ``llampc reproduce --suite high-fidelity``
(:mod:`llampc.experiments.hifi_suite`), which this script runs with its arguments.

Races run one at a time here (``--workers 1``, as this script always did) unless ``--workers`` is
given. Results go to ``OUT/high-fidelity/`` (``--out``, default ``docs/results``).

Usage: ``python benchmarks/highfidelity_grid.py [--tracks Norisring,Spielberg] [--runs 2] [--laps 3]
[--only controller=lla] [--out docs/results]`` (see ``llampc reproduce --help``).
"""

from __future__ import annotations

import sys

from llampc.cli.main import main

if __name__ == "__main__":
    argv = sys.argv[1:]
    if not any(a == "--workers" or a.startswith("--workers=") for a in argv):
        argv = ["--workers", "1", *argv]
    sys.exit(main(["reproduce", "--suite", "high-fidelity", *argv]))
