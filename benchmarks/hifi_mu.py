"""Why the full-size LLA-MPC's friction estimate is off, per bank structure, and the gated family fit (issue 16).

Records the Oracle's 3-lap ``linear-decay`` race of a TUM circuit on the ``commonroad-mb`` plant at
the LLA-MPC's speed scale (cached), then replays its samples (1) through each structure's
one-parameter friction family (the nominal shape, peaks ``Df, Dr x g``; the best ``g`` of each
window of W = 25 samples, split by what the window holds: braking in a turn, a turn on part throttle
or coasting), (2) through a look-back over a bank of the preset's prior in each structure (the
race's estimator: the 100 best models, gamma 0.6) and (3) through the gated family estimate
(``[lookback] mu_family``, :class:`~llampc.adaptation.FamilyFrictionEstimator`) per structure.
Prints the mean estimate against the truth at full grip (f = 1) and at 0.6, and the signed / absolute
error before, during and after the decay.

Usage: ``python benchmarks/hifi_mu.py [--track Norisring] [--n 3000] [--cache /tmp/hifi-mu]`` (a
few minutes); ``--family-only --memory 5 10`` only (3) (under a minute);
``--race stiffness 10 [--race-speed-scale 0.85]``: instead one closed-loop LLA-MPC race of the
high-fidelity configuration with ``[lookback] mu_family = "stiffness"``, ``mu_memory = 10`` (``off``:
the bank's estimate), printed as a table row (2-7 minutes).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from llampc.adaptation import (
    FamilyFrictionEstimator,
    FrictionEstimator,
    LookBack,
    sample_bank,
)
from llampc.experiments.highfidelity import LLA_SPEED_SCALE, race_settings
from llampc.experiments.runner import run_race
from llampc.simulation.commonroad import oracle_theta
from llampc.vehicle import get_model, rk4
from llampc.vehicle.presets import FULLSIZE, get_preset

SHARED = Path(os.environ.get("LLAMPC_SHARED", "/work/shared"))
STATES = ("x", "y", "psi", "vx", "vy", "omega")
STRUCTURES = ("ellipse", "stiffness", "dynamic")
WINDOW = 25
GRID = np.linspace(0.3, 1.3, 51)


def record(track: str, cache: Path, speed_scale: float = LLA_SPEED_SCALE) -> dict:
    """The Oracle's 3-lap linear-decay race at ``speed_scale`` (default the LLA-MPC's; cached as .npz)."""
    path = cache / f"{track}-oracle-{speed_scale:g}.npz"
    if not path.exists():
        st = race_settings(SHARED / "tracks" / "tum" / f"{track}.csv", "oracle", 0, 3, speed_scale=speed_scale)
        tr = run_race(st, {}).trace
        cache.mkdir(parents=True, exist_ok=True)
        np.savez(path, **{k: np.asarray(tr[k], float) for k in ("t", *STATES, "d", "delta", "mu_true")})
    z = np.load(path)
    return {k: z[k] for k in z.files}


def samples(rec: dict):
    """``(x_prev, u, x_next, mu_true, t)`` of the recorded race."""
    X = np.column_stack([rec[k] for k in STATES])
    U = np.column_stack([rec["d"], rec["delta"]])
    return X[:-1], U[1:], X[1:], rec["mu_true"][1:], rec["t"][1:]


def family_theta(structure: str, g: float) -> np.ndarray:
    """The nominal car at friction ``g`` x in ``structure`` (``B`` per peak force moves as ``1 / g``;
    ``B`` per axle load stays)."""
    th = oracle_theta(FULLSIZE, g)
    if structure != "dynamic":
        th[[0, 1]] = FULLSIZE.theta[[0, 1]]
    return th


def family_windows(rec: dict, structure: str):
    """Per window (ending at each sample from the W-th on): the best family ``mu``, the truth, and masks."""
    x0, u, x1, mt, _ = samples(rec)
    f = get_model(structure).numpy
    err = np.array([np.sum((rk4(f, x0, u, family_theta(structure, g)[None, :], FULLSIZE.fixed, 0.02, 1) - x1) ** 2,
                           axis=-1) for g in GRID])
    cs = np.cumsum(err, axis=1)
    best = GRID[np.argmin(cs[:, WINDOW:] - cs[:, :-WINDOW], axis=0)] * FULLSIZE.mu
    truth = mt[WINDOW:]
    util = np.abs(x0[:, 3] * x0[:, 5])[WINDOW:] / (9.81 * truth)
    d = sliding_window_view(u[:, 0], WINDOW)[1:]
    turn = util > 0.25
    masks = {"turn, braking": turn & (d.min(1) <= -0.1), "turn, part throttle or coasting":
             turn & (d.min(1) > -0.1) & (d.max(1) < 0.3), "all windows": np.ones_like(turn)}
    return best, truth, masks


def bank_replay(rec: dict, structure: str, n: int, seed: int = 0) -> np.ndarray:
    """The race estimator's ``mu`` per sample over a bank of the preset's prior in ``structure``."""
    bounds = dataclasses.replace(get_preset("fullsize").bank_bounds(), structures={structure: 1.0})
    bank = sample_bank(n, bounds, np.random.default_rng(seed), structures=(structure,), nominal=FULLSIZE)
    lb, est = LookBack(bank, window=WINDOW), FrictionEstimator(0.6, 1.0, 100)
    x0, u, x1, _, _ = samples(rec)
    mu = np.empty(len(u))
    for k in range(len(u)):
        lb.update(x0[k], u[k], x1[k])
        mu[k] = est.update_from(lb)
    return mu


def family_replay(rec: dict, structure: str = "stiffness", memory: float = 10.0, gate=(0.25, -0.1, 0.3)):
    """The gated family estimate (``[lookback] mu_family``) per sample, and the share of gated samples."""
    lb = LookBack(sample_bank(1, None, np.random.default_rng(0), nominal=FULLSIZE), window=WINDOW)
    est = FamilyFrictionEstimator(FULLSIZE, structure, memory, gate, window=WINDOW)
    x0, u, x1, _, _ = samples(rec)
    mu = np.empty(len(u))
    for k in range(len(u)):
        lb.update(x0[k], u[k], x1[k])
        mu[k] = est.update_from(lb)
    return mu, est.n_gated / len(u)


def phases(mt: np.ndarray, t: np.ndarray) -> dict:
    """Masks of the samples before the decay, during it (from 2 s after its start) and after it."""
    t0 = t[np.flatnonzero(np.diff(mt) != 0)[0]]
    low = mt <= mt.min() + 1e-4
    return {"before": t < t0, "decay": (t >= t0 + 2) & ~low, "after (0.6 x)": low, "from 2 s": t >= t0 + 2}


def closed_loop(track: str, family: str, memory: float, speed_scale: float = LLA_SPEED_SCALE) -> None:
    """One LLA-MPC race of the high-fidelity configuration with ``[lookback] mu_family`` (``off``: the
    bank's estimate, the preset before the family); prints its end, laps, time off track, step times and the mu error per phase."""
    import time

    st = race_settings(SHARED / "tracks" / "tum" / f"{track}.csv", "lla", 0, 3, speed_scale=speed_scale)
    tables = {"lookback": {"mu_family": "off"} if family == "off" else {"mu_family": family, "mu_memory": memory}}
    t0 = time.perf_counter()
    res = run_race(st, tables)
    wall = time.perf_counter() - t0
    tr, sm = res.trace, res.summary
    mt, t = np.asarray(tr["mu_true"], float), np.asarray(tr["t"], float)
    e = np.asarray(tr["mu_est"], float) - mt
    laps = " ".join(f"{x:.2f}" for x in sm["lap_times_s"])
    print(f"| {track} | {family} {memory:g} s, speed {speed_scale:g} | {sm['end_reason']} | {laps} | {sm['violation_time_s']:.2f} | "
          + " | ".join(f"{e[m].mean():+.3f} / {np.abs(e[m]).mean():.3f}" for m in phases(mt, t).values())
          + f" | {sm['step_time_ms']['median']:.1f} / {sm['step_time_ms']['p99']:.1f} | {wall:.0f} |", flush=True)


def _row(name: str, e: np.ndarray, mt: np.ndarray, t: np.ndarray) -> str:
    return f"| {name} | " + " | ".join(f"{e[m].mean():+.3f} / {np.abs(e[m]).mean():.3f}" for m in phases(mt, t).values()) + " |"


def print_families_and_banks(rec: dict, n: int) -> None:
    """The family table per window kind and the bank replays per structure."""
    print("| structure | windows | mean family mu at f = 1 (truth 1.049) | at f = 0.6 (truth 0.629) |\n|---|---|---|---|")
    for s in STRUCTURES:
        best, truth, masks = family_windows(rec, s)
        for name, m in masks.items():
            hi, lo = m & (truth > 1.04), m & (truth < 0.64)
            print(f"| {s} | {name} | {best[hi].mean():.3f} | {best[lo].mean():.3f} |")
    _, _, _, mt, t = samples(rec)
    print(f"\n| bank ({n}, preset prior) | " + " | ".join(f"{p} bias / mae" for p in phases(mt, t)) + " |\n|---|" + "---|" * 4)
    for s in STRUCTURES:
        print(_row(s, bank_replay(rec, s, n) - mt, mt, t))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--track", default="Norisring")
    ap.add_argument("--n", type=int, default=3000)
    ap.add_argument("--cache", default="/tmp/hifi-mu")
    ap.add_argument("--speed-scale", type=float, default=LLA_SPEED_SCALE,
                    help="speed scale of the recorded Oracle race (default: the LLA-MPC's)")
    ap.add_argument("--memory", type=float, nargs="+", default=[10.0],
                    help="time constants [s] of the gated family estimate ([lookback] mu_family) to replay")
    ap.add_argument("--family-only", action="store_true", help="only the gated family estimates")
    ap.add_argument("--race", nargs=2, metavar=("FAMILY", "MEMORY"),
                    help="instead: one closed-loop LLA-MPC race on --track with [lookback] mu_family = FAMILY "
                    "('off': the preset) and mu_memory = MEMORY")
    ap.add_argument("--race-speed-scale", type=float, default=LLA_SPEED_SCALE,
                    help="the LLA-MPC's speed scale in --race (default: the preset's)")
    args = ap.parse_args()
    if args.race:
        return closed_loop(args.track, args.race[0], float(args.race[1]), args.race_speed_scale)
    rec = record(args.track, Path(args.cache), args.speed_scale)
    print(f"## {args.track}: the Oracle at speed scale {args.speed_scale}, {len(rec['t']) - 1} samples\n")
    if not args.family_only:
        print_families_and_banks(rec, args.n)
    _, _, _, mt, t = samples(rec)
    print("\n| gated family estimate (mu_family) | " + " | ".join(f"{p} bias / mae" for p in phases(mt, t))
          + " |\n|---|" + "---|" * 4)
    for s in STRUCTURES:
        for memory in args.memory:
            mu, share = family_replay(rec, s, memory)
            print(_row(f"{s}, memory {memory:g} s ({share:.0%} of samples gated)", mu - mt, mt, t))


if __name__ == "__main__":
    main()
