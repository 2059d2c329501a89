"""Which model structure the look-back selects against the multibody plant, and when (issue 16, remark 2).

Records the Oracle's lap of a TUM circuit on the ``commonroad-mb`` plant at constant friction factors
(1.0 and 0.6 of nominal: the ends of ``linear-decay``), then replays the samples through a look-back
(window 25, the race's) over banks of each single structure and of their mix (the prior of the
full-size preset, ``--wide``: ``Df, Dr`` 0.3-1.5 x, the others +-30 %; N models per bank, equal thirds
in the mix). Prints, per bank: the one-step error of the selected model on the next sample (out of
the window), the mean |mu - truth| of the top-100 mean (unsmoothed) and, for the mix, the share of
each structure among the selections by speed and lateral acceleration. Also the per-state RMS
one-step error of the nominal car in the dynamic and ellipse structures, and the error of the best
member of each structure's one-parameter friction family (nominal shape at friction g) over the lap.

Usage: ``python benchmarks/hifi_structures.py [--track Norisring] [--n 3000] [--factors 1 0.6]
[--cache /tmp/hifi-rec] [--wide]`` (a few minutes; the laps are cached).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from llampc.adaptation import BankBounds, LookBack, sample_bank
from llampc.experiments.highfidelity import race_settings
from llampc.experiments.runner import run_race
from llampc.simulation.commonroad import oracle_theta
from llampc.vehicle import get_model, rk4
from llampc.vehicle.presets import FULLSIZE, get_preset

SHARED = Path(os.environ.get("LLAMPC_SHARED", "/work/shared"))
STATES = ("x", "y", "psi", "vx", "vy", "omega")
STRUCTURES = ("dynamic", "kinematic", "ellipse")


def record(track: str, factor: float, cache: Path) -> dict:
    """The Oracle's lap at a constant friction ``factor``: arrays of the trace (cached as .npz)."""
    path = cache / f"{track}-oracle-{factor:g}.npz"
    if not path.exists():
        tables = {} if factor == 1 else {"scenario": {"kind": "linear", "onset": "t>=0", "factor": factor,
                                                      "duration": 0.02}}
        st = race_settings(SHARED / "tracks" / "tum" / f"{track}.csv", "oracle", 0, 1,
                           scenario="constant" if factor == 1 else "linear-decay")
        tr = run_race(st, tables).trace
        cache.mkdir(parents=True, exist_ok=True)
        np.savez(path, **{k: np.asarray(tr[k], float) for k in (*STATES, "d", "delta", "mu_true")})
    z = np.load(path)
    return {k: z[k] for k in z.files}


def samples(rec: dict):
    """``(x_prev (n, 6), u (n, 2), x_next (n, 6), mu_true (n,))`` of a recorded lap."""
    X = np.column_stack([rec[k] for k in STATES])
    U = np.column_stack([rec["d"], rec["delta"]])
    return X[:-1], U[1:], X[1:], rec["mu_true"][1:]


GRID = np.linspace(0.3, 1.5, 61)
"""Friction factors of the families."""


def family_errors(rec: dict, structure: str, grid=GRID):
    """``(g*, error at g*, error at the truth)``: the best member of ``structure``'s friction family
    (nominal ``Df, Dr x g``; ``Bf, Br / g`` for the dynamic and kinematic models, whose ``B`` is the
    stiffness per peak force) by the summed squared one-step error over the lap."""
    x0, u, x1, mu = samples(rec)
    f = get_model(structure).numpy
    errs = []
    for g in grid:
        th = oracle_theta(FULLSIZE, g)
        if structure == "ellipse":
            th[[0, 1]] = FULLSIZE.theta[[0, 1]]
        errs.append(float(np.sum((rk4(f, x0, u, th[None, :], FULLSIZE.fixed, 0.02, 1) - x1) ** 2)))
    errs = np.array(errs)
    k_true = int(np.argmin(np.abs(grid - np.median(mu) / FULLSIZE.mu)))
    return float(grid[np.argmin(errs)]), float(errs.min()), float(errs[k_true])


def nominal_rms(rec: dict, structure: str) -> dict:
    """Per-state RMS one-step (20 ms) prediction error of the nominal full-size car in ``structure``
    (the preset's parameters at the lap's friction, by the family rule of :func:`family_errors`)."""
    x0, u, x1, mu = samples(rec)
    th = oracle_theta(FULLSIZE, float(np.median(mu)) / FULLSIZE.mu)
    if structure == "ellipse":
        th[[0, 1]] = FULLSIZE.theta[[0, 1]]
    err = rk4(get_model(structure).numpy, x0, u, th[None, :], FULLSIZE.fixed, 0.02, 1) - x1
    return {n: float(np.sqrt(np.mean(err[:, i] ** 2))) for i, n in enumerate(STATES)}


def replay(rec: dict, structures, n: int, seed: int = 0, window: int = 25, top_k: int = 100, wide=False):
    """Replay a lap through a look-back over a bank of ``structures``: per sample, the selected
    structure, the selected model's error on the next sample, the top-K mean mu."""
    bounds = BankBounds.uniform((0.3, 1.5), 0.3) if wide else get_preset("fullsize").bank_bounds()
    bank = sample_bank(n, bounds, np.random.default_rng(seed), structures=structures, nominal=FULLSIZE)
    lb = LookBack(bank, window=window)
    x0, u, x1, _ = samples(rec)
    sel, nxt, mu = np.full(len(u), -1), np.full(len(u), np.nan), np.full(len(u), np.nan)
    prev = None
    for k in range(len(u)):
        best = lb.update(x0[k], u[k], x1[k])
        if prev is not None:
            nxt[k] = lb.newest_errors[prev]
        if best is not None:
            sel[k] = bank.structure[best]
            mu[k] = bank.mu[lb.best_k(top_k)].mean()
        prev = best
    return bank.structures, sel, nxt, mu


def bins(rec: dict):
    """Speed and |lateral acceleration| bins of each sample."""
    x0, _, _, _ = samples(rec)
    v, ay = x0[:, 3], np.abs(x0[:, 3] * x0[:, 5])
    return {"v<20": v < 20, "v 20-35": (v >= 20) & (v < 35), "v>=35": v >= 35,
            "ay<2": ay < 2, "ay 2-5": (ay >= 2) & (ay < 5), "ay>=5": ay >= 5}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--track", default="Norisring")
    ap.add_argument("--n", type=int, default=3000)
    ap.add_argument("--factors", type=float, nargs="*", default=[1.0, 0.6])
    ap.add_argument("--cache", default="/tmp/hifi-rec")
    ap.add_argument("--wide", action="store_true", help="the wide prior (before issue 16's bank)")
    args = ap.parse_args()
    for factor in args.factors:
        rec = record(args.track, factor, Path(args.cache))
        print(f"\n## {args.track}, friction factor {factor:g} (mu {np.median(rec['mu_true']):.3f}), {len(rec['t']) - 1} samples")
        print("\n| structure family | best g | error at best g | error at true g |\n|---|---|---|---|")
        for s in STRUCTURES:
            g, e, et = family_errors(rec, s)
            print(f"| {s} | {g:.2f} | {e:.2f} | {et:.2f} |")
        print("\n| nominal model | " + " | ".join(f"RMS {n}" for n in STATES) + " |\n|---|" + "---|" * 6)
        for s in ("dynamic", "ellipse"):
            r = nominal_rms(rec, s)
            print(f"| {s} | " + " | ".join(f"{r[n]:.2e}" for n in STATES) + " |")
        print("\n| bank | next-sample error (mean) | mean abs mu err (top-100) |\n|---|---|---|")
        mixed = None
        for structs in [(s,) for s in STRUCTURES] + [STRUCTURES]:
            names, sel, nxt, mu = replay(rec, structs, args.n, wide=args.wide)
            err = float(np.nanmean(np.abs(mu - rec["mu_true"][1:])))
            print(f"| {'+'.join(structs)} | {np.nanmean(nxt):.4f} | {err:.3f} |")
            if len(structs) > 1:
                mixed = names, sel
        names, sel = mixed
        print("\n| samples | n | " + " | ".join(f"{s} %" for s in names) + " |\n|---|---|" + "---|" * len(names))
        for label, m in bins(rec).items():
            m = m & (sel >= 0)
            shares = [100.0 * np.mean(sel[m] == i) if m.any() else float("nan") for i in range(len(names))]
            print(f"| {label} | {int(m.sum())} | " + " | ".join(f"{x:.0f}" for x in shares) + " |")


if __name__ == "__main__":
    main()
