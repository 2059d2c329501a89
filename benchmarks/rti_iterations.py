"""Adaptive real-time iteration (``[mpc] rti_max_iter``, ``rti_reiterate_tol``, ``rti_reiterate_on``).

Races, one at a time, for each variant of ``[mpc]`` settings given: the cells of ``--cells``
(``switchback``: the default race on built-in switchback, scenario ``sudden``; ``constant``: ETHZ
and ETHZMobil at constant grip; ``grid``: the other built-in tracks and the paper grid subset of
``model_mean_check.py``), the Oracle (seed 0) and LLA-MPC (``--seeds``). Prints one JSON line per
race (laps, off-track time, end, steering steps at the rate bound, controller step time) and a
table per variant. Figures: benchmarks/README.md, "Adaptive real-time iteration".

    python benchmarks/rti_iterations.py --cells switchback constant \\
        --variants 'today={}' 'x2={"rti_max_iter": 2}'
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

SHARED = os.environ.get("LLAMPC_SHARED", "/work/shared")


def cells(which):
    """(name, track, scenario) of the cells named in ``which``."""
    from llampc.tracks.builtin import list_tracks

    out = []
    if "switchback" in which:
        out.append(("switchback sudden", "switchback", "sudden"))
    if "constant" in which:
        out += [(f"{tr} constant", f"{SHARED}/tracks/{tr}.csv", "constant") for tr in ("ethz", "ethzmobil")]
    if "grid" in which:
        out += [(f"{n} sudden", n, "sudden") for n in list_tracks() if n != "switchback"]
        out += [(f"{tr} {sc}", f"{SHARED}/tracks/{tr}.csv", sc) for tr in ("ethz", "ethzmobil")
                for sc in ("paper-exp1", "paper-exp2", "paper-exp3")]
    return out


def race(track, scenario, controller, seed, mpc):
    """One race's numbers: laps, off-track time, end, steering steps at the rate bound, step times."""
    from llampc.experiments.runner import RaceSettings, run_race
    from llampc.vehicle import ORCA_LIMITS

    rs = RaceSettings(track=track, scenario=scenario, controller=controller, seed=seed)
    r = run_race(rs, {"mpc": dict(mpc)} if mpc else {})
    s, tr = r.summary, r.trace
    rate = ORCA_LIMITS.delta_rate_max * rs.dt
    at_bound = np.abs(np.diff(np.asarray(tr["delta"], float))) >= 0.999 * rate
    st = np.asarray(tr["step_time_ms"], float)
    return {"laps": s["lap_times_s"], "off": s["violation_time_s"], "end": s["end_reason"],
            "rate_steps": int(at_bound.sum()), "steps": int(len(st)),
            "step_ms_median": float(np.median(st)), "step_ms_p99": float(np.percentile(st, 99))}


def table(rows, name):
    """Markdown table of variant ``name``'s races."""
    lines = [f"\n{name}", "| cell | controller seed | laps [s] | off [s] | end | steps at rate bound |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        if r["variant"] == name:
            lines.append(f"| {r['cell']} | {r['controller']} {r['seed']} | "
                         f"{' / '.join(f'{x:.3f}' for x in r['laps'])} | {r['off']:.2f} | {r['end']} | "
                         f"{r['rate_steps']} of {r['steps']} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", nargs="+", default=["switchback", "constant"],
                    choices=["switchback", "constant", "grid"])
    ap.add_argument("--variants", nargs="+", default=['today={}'],
                    help="NAME=JSON of [mpc] settings, e.g. 'x2={\"rti_max_iter\": 2}'")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--controllers", nargs="+", default=["oracle", "lla"], choices=["oracle", "lla"])
    args = ap.parse_args(argv)
    variants = [(v.split("=", 1)[0], json.loads(v.split("=", 1)[1])) for v in args.variants]
    rows = []
    for cell, track, sc in cells(args.cells):
        for name, mpc in variants:
            for ctrl in args.controllers:
                for seed in ([0] if ctrl == "oracle" else args.seeds):
                    r = dict(variant=name, cell=cell, controller=ctrl, seed=seed, **race(track, sc, ctrl, seed, mpc))
                    rows.append(r)
                    print(json.dumps(r), flush=True)
    for name, _ in variants:
        print(table(rows, name))
    return 0


if __name__ == "__main__":
    sys.exit(main())
