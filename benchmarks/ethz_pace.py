"""Gate of a reference/MPC candidate (issue 14, "beat the paper's laps on ETHZ"): closed-loop races.

Cells: ETHZ ``constant``, ``paper-exp1``, ``paper-exp2``; ETHZMobil ``paper-exp3``; the built-in tracks
(scenario ``sudden``); Oracle seed 0, LLA-MPC seeds 0-2 each, one race at a time. ``--tables`` is a
JSON object of settings tables (e.g. ``'{"planner": {"allowance": 0.01}}'``), applied to every race.
Prints one JSON line per race, then a table: laps, LLA lap / Oracle lap per lap, time off track
(whole body). Figures: benchmarks/README.md, "ETHZ pace".

    python benchmarks/ethz_pace.py --tables '{"planner": {"allowance": 0.01}}' --cells ethz
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from llampc.vehicle.params import ORCA_HALF_WIDTH

SHARED = os.environ.get("LLAMPC_SHARED", "/work/shared")
GROUPS = ("ethz", "ethzmobil", "builtin", "oval", "switchback", "kidney", "sprint")


def cells(groups):
    """(name, track, scenario) of the cells of the given groups."""
    from llampc.tracks.builtin import list_tracks

    out = []
    if "ethz" in groups:
        out += [("ethz", f"{SHARED}/tracks/ethz.csv", sc) for sc in ("constant", "paper-exp1", "paper-exp2")]
    if "ethzmobil" in groups:
        out += [("ethzmobil", f"{SHARED}/tracks/ethzmobil.csv", "paper-exp3")]
    out += [(name, name, "sudden") for name in list_tracks() if "builtin" in groups or name in groups]
    return out


def race(track, scenario, controller, seed, tables):
    """Laps [s], time off track [s] and end reason of one race."""
    import copy

    from llampc.experiments.runner import RaceSettings, run_race

    res = run_race(RaceSettings(track=track, scenario=scenario, controller=controller, seed=seed),
                   copy.deepcopy(tables))
    s, clear = res.summary, body_clearance(res.track, res.trace)
    return {"laps": s["lap_times_s"], "off": s["violation_time_s"], "end": s["end_reason"],
            "body_off": float(np.sum(clear < 0) * 0.02), "min_clear_mm": float(clear.min() * 1e3)}


def body_clearance(track, trace, half_width=ORCA_HALF_WIDTH, half_length=0.05) -> np.ndarray:
    """Per step, the smallest clearance [m] of the car body's four corners (a ``2 half_length`` x
    ``2 half_width`` rectangle about the centre of mass) to the borders (< 0: a corner is outside).
    The race's own on-track test checks a disc of ``half_width`` about the centre of mass only."""
    x, y, psi = (np.asarray(trace[k], float) for k in ("x", "y", "psi"))
    c, sn = np.cos(psi), np.sin(psi)
    out = []
    for a, b in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        xy = np.stack([x + a * half_length * c - b * half_width * sn,
                       y + a * half_length * sn + b * half_width * c], axis=-1)
        s, n = track.project(xy)
        _, _, wl, wr = track.interpolate(s)
        out.append(np.minimum(wl - n, n + wr))
    return np.min(out, axis=0)


def table(rows, grid) -> list[str]:
    """Markdown lines: one per cell."""
    lines = ["| cell | Oracle laps | LLA laps (seeds) | LLA/Oracle | off track [s] (Oracle, LLA seeds) | body off [s] | min body clearance [mm] |",
             "|---|---|---|---|---|---|---|"]
    for name, _, sc in grid:
        cell = f"{name} {sc}"
        o = next(r for r in rows if r["cell"] == cell and r["controller"] == "oracle")
        ll = [r for r in rows if r["cell"] == cell and r["controller"] == "lla"]
        ratios = [x for r in ll for x in r["ratio"]] or [float("nan")]
        laps = " / ".join(" ".join(f"{x:.3f}" for x in r["laps"]) for r in ll)
        offs = " ".join(f"{r['off']:.2f}" for r in [o] + ll)
        body = " ".join(f"{r['body_off']:.2f}" for r in [o] + ll)
        clear = " ".join(f"{r['min_clear_mm']:.1f}" for r in [o] + ll)
        lines.append(f"| {cell} | {' '.join(f'{x:.3f}' for x in o['laps'])} | {laps} | "
                     f"{min(ratios):.4f}-{max(ratios):.4f} | {offs} | {body} | {clear} |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tables", default="{}", help="JSON object of settings tables for every race")
    ap.add_argument("--cells", nargs="+", default=list(GROUPS), choices=GROUPS)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = ap.parse_args(argv)
    tables = json.loads(args.tables)
    grid = cells(args.cells)
    rows = []
    for name, track, sc in grid:
        ref = race(track, sc, "oracle", 0, tables)
        rows.append(dict(cell=f"{name} {sc}", controller="oracle", seed=0, **ref))
        print(json.dumps(rows[-1]), flush=True)
        for seed in args.seeds:
            r = race(track, sc, "lla", seed, tables)
            ratio = [a / b for a, b in zip(r["laps"], ref["laps"], strict=False)]
            rows.append(dict(cell=f"{name} {sc}", controller="lla", seed=seed, ratio=ratio, **r))
            print(json.dumps(rows[-1]), flush=True)
    print(f"\ntables = {json.dumps(tables)}")
    print("\n".join(table(rows, grid)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
