"""How much floating-point noise moves a race's numbers: the basis of the cross-platform tolerances
of ``tests/experiments/test_committed_results.py``.

Another CPU, compiler or patch release of numpy/CasADi/OSQP changes the last bits of the MPC's QP
iterates and of the plant; the closed loop amplifies them. This script imitates that with the
smallest perturbations there are: one component of the first observed state moved by 1e-14 to
1e-11 (its own units), and reruns a committed cell of ``docs/results`` with each. It prints, per
cell, the largest change of every compared quantity over all perturbations beside the tolerance
the test allows on another platform, and what a real change (the committed numbers of a cell
against a rerun) gives when the code changed.

    python benchmarks/float_noise.py [--cells PATTERN ...] [--eps 1e-14 1e-13 1e-12 1e-11]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from llampc.experiments.runner import RaceSettings, run_race
from llampc.tracks import shared_dir

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "experiments"))
from test_committed_results import CELLS, CROSS_PLATFORM, compared  # noqa: E402


def committed(pattern: str) -> dict:
    hits = sorted((ROOT / "docs" / "results" / "runs").glob(pattern))
    return json.loads((hits[0] / "summary.json").read_text())


def rerun(summary: dict, track: Path, eps: float = 0.0, comp: int = 0) -> dict:
    fields = {f.name for f in dataclasses.fields(RaceSettings)}
    s = RaceSettings(**{k: v for k, v in summary["settings"].items() if k in fields and k != "track"})
    s = dataclasses.replace(s, track=str(track))

    def observe(k, x):
        if k == 0 and eps:
            x = x.copy()
            x[comp] += eps
        return x

    return run_race(s, observe=observe).summary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cells", nargs="+", default=list(CELLS))
    ap.add_argument("--eps", nargs="+", type=float, default=[1e-14, 1e-13, 1e-12, 1e-11])
    args = ap.parse_args(argv)
    shared = shared_dir()
    if shared is None:
        sys.exit("needs the paper tracks: set LLAMPC_SHARED to the folder holding tracks/ethzmobil.csv")
    for pattern in args.cells:
        c = committed(pattern)
        track = shared / "tracks" / f"{c['track'].lower()}.csv"
        base = compared(rerun(c, track))
        worst = {k: 0.0 for k in base}
        for eps in args.eps:
            for comp in range(6):
                got = compared(rerun(c, track, eps, comp))
                for k in base:
                    worst[k] = max(worst[k], abs(got[k] - base[k]) / (abs(base[k]) if k in _REL else 1.0))
        real = compared(c)
        print(f"\n{pattern}  ({len(args.eps) * 6} perturbed reruns)")
        print(f"  {'quantity':24s} {'noise (max)':>12s} {'tolerance':>10s} {'committed vs rerun':>20s}")
        for k in base:
            kind, tol = CROSS_PLATFORM[k]
            diff = abs(real[k] - base[k]) / (abs(base[k]) if kind == "rel" else 1.0)
            print(f"  {k:24s} {worst[k]:12.3g} {tol:10.3g} ({kind}) {diff:14.3g}")
    return 0


_REL = {k for k, (kind, _) in CROSS_PLATFORM.items() if kind == "rel"}

if __name__ == "__main__":
    raise SystemExit(main())
