"""Regression check of ``[lookback] model_mean`` (issue 14, constant-grip flying laps).

Races, one at a time: the built-in tracks (scenario ``sudden``; Oracle seed 0, LLA-MPC seeds 0-2), the
paper grid subset ETHZ + ETHZMobil x paper-exp1/2/3 (Oracle seed 0, LLA-MPC seeds 0-2) and the
constant-grip laps on both tracks, LLA-MPC with each ``model_mean`` given (``arithmetic`` is the code
before the change, bit for bit). Prints one JSON line per race and a table per ``model_mean``: laps,
off-track time, LLA lap / Oracle lap per lap. Figures: benchmarks/README.md, "Constant-grip flying laps".

    python benchmarks/model_mean_check.py --means geometric arithmetic
"""

from __future__ import annotations

import argparse
import json
import os
import sys

SHARED = os.environ.get("LLAMPC_SHARED", "/work/shared")


def cells():
    """(name, track, scenario) of every cell."""
    from llampc.tracks.builtin import list_tracks

    out = [(name, name, "sudden") for name in list_tracks()]
    for tr in ("ethz", "ethzmobil"):
        for sc in ("paper-exp1", "paper-exp2", "paper-exp3", "constant"):
            out.append((tr, f"{SHARED}/tracks/{tr}.csv", sc))
    return out


def race(track, scenario, controller, seed, mean=None):
    from llampc.experiments.runner import RaceSettings, run_race

    tables = {} if mean is None else {"lookback": {"model_mean": mean}}
    s = run_race(RaceSettings(track=track, scenario=scenario, controller=controller, seed=seed), tables).summary
    return {"laps": s["lap_times_s"], "off": s["violation_time_s"], "end": s["end_reason"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--means", nargs="+", default=["geometric", "arithmetic"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = ap.parse_args(argv)
    rows = []
    for name, track, sc in cells():
        ref = race(track, sc, "oracle", 0)
        rows.append(dict(cell=f"{name} {sc}", controller="oracle", seed=0, mean=None, **ref))
        print(json.dumps(rows[-1]), flush=True)
        for mean in args.means:
            for seed in args.seeds:
                r = race(track, sc, "lla", seed, mean)
                ratio = [a / b for a, b in zip(r["laps"], ref["laps"], strict=False)]
                rows.append(dict(cell=f"{name} {sc}", controller="lla", seed=seed, mean=mean, ratio=ratio, **r))
                print(json.dumps(rows[-1]), flush=True)
    for mean in args.means:
        print(f"\nmodel_mean = {mean}")
        print("| cell | Oracle laps | LLA laps (seeds) | LLA/Oracle | off track [s] |")
        print("|---|---|---|---|---|")
        for name, _, sc in cells():
            cell = f"{name} {sc}"
            o = next(r for r in rows if r["cell"] == cell and r["controller"] == "oracle")
            ll = [r for r in rows if r["cell"] == cell and r.get("mean") == mean]
            ratios = [x for r in ll for x in r["ratio"]]
            laps = " / ".join(" ".join(f"{x:.3f}" for x in r["laps"]) for r in ll)
            offs = " ".join(f"{r['off']:.2f}" for r in [o] + ll)
            print(f"| {cell} | {' '.join(f'{x:.3f}' for x in o['laps'])} | {laps} | "
                  f"{min(ratios):.4f}-{max(ratios):.4f} | {offs} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
