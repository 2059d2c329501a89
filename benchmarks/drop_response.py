"""Sudden friction drop at the limit: LLA-MPC with and without the drop detector, beside the Oracle.

For every track, scenario, bank size and seed it races

* ``before``: LLA-MPC with the detector off (``[lookback] drop_samples = 0``: main's behaviour),
* ``after``: LLA-MPC with the package defaults (the detector on),
* ``oracle``: the Oracle once per track and scenario (it does not depend on the seed or the bank),

and prints per cell and variant the mean race time of the runs that finished, the worst lap of any
seed against the Oracle's same lap, the mean and maximum off-track time, the runs off the track, the
runs that did not finish and the detections per run (see benchmarks/README.md, "Sudden drop at the
limit"). ``--json`` appends one row per race as it ends (a long run can be stopped and reprinted with
``--from-json``).

Usage::

    python benchmarks/drop_response.py --tracks switchback --scenarios sudden --seeds 0 1 2
    python benchmarks/drop_response.py --seeds 0 1 2 3 4 5 6 7 8 9 --bank-sizes 10000 20000 --json rows.jsonl
    python benchmarks/drop_response.py --from-json rows.jsonl
"""

from __future__ import annotations

import argparse
import json
import math
import time

TRACKS = {"ethz": "/work/shared/tracks/ethz.csv", "ethzmobil": "/work/shared/tracks/ethzmobil.csv",
          "switchback": ""}
VARIANTS = {"before": {"lookback": {"drop_samples": 0}}, "after": {}}


def one_race(track: str, scenario: str, variant: str, seed: int, bank_size: int, laps: int) -> dict:
    """One race; its row (lap times, off-track time, end, detections)."""
    from llampc.control.controllers import LLAController
    from llampc.experiments.runner import RaceSettings, run_race

    built = []
    reset = LLAController.reset

    def spy(self, x0):  # the controller the race builds, to read its detector's count
        reset(self, x0)
        built.append(self)

    controller = "oracle" if variant == "oracle" else "lla"
    settings = RaceSettings(track=TRACKS.get(track, track), controller=controller, scenario=scenario,
                            laps=laps, bank_size=bank_size, seed=seed)
    t0 = time.perf_counter()
    LLAController.reset = spy
    try:
        s = run_race(settings, json.loads(json.dumps(VARIANTS.get(variant, {})))).summary
    finally:
        LLAController.reset = reset
    drop = built[-1].drop if built else None
    return {"track": track, "scenario": scenario, "variant": variant, "seed": seed, "bank_size": bank_size,
            "laps": laps, "lap_times_s": s["lap_times_s"], "laps_completed": s["laps_completed"],
            "violation_time_s": s["violation_time_s"], "end_reason": s["end_reason"],
            "mu_abs_error_mean": s["mu_abs_error_mean"],
            "detections": None if drop is None else drop.detections, "wall_s": time.perf_counter() - t0}


def cell_text(rows: list[dict], oracle: dict | None) -> str:
    """``mean race time [s], worst lap vs Oracle [%], off mean/max [s], off runs, unfinished, detections``."""
    done = [r for r in rows if r["laps_completed"] == r["laps"]]
    race = sum(sum(r["lap_times_s"]) for r in done) / len(done) if done else math.nan
    worst = math.nan
    if oracle is not None and oracle["laps_completed"] == oracle["laps"]:
        worst = max((100.0 * (t / o - 1.0) for r in rows for t, o in zip(r["lap_times_s"], oracle["lap_times_s"], strict=False)),
                    default=math.nan)
    off = [r["violation_time_s"] for r in rows]
    n_off = sum(v > 0 for v in off)
    det = [r["detections"] for r in rows if r["detections"] is not None]
    parts = [f"{race:.2f}" if done else "-", f"{worst:+.2f} %" if math.isfinite(worst) else "-",
             f"off {sum(off) / len(off):.3f}/{max(off):.2f}", f"{n_off}/{len(rows)} off",
             f"{len(rows) - len(done)}/{len(rows)} unfinished"]
    if det:
        parts.append(f"det {sum(det) / len(det):.1f}")
    return ", ".join(parts)


def table(rows: list[dict]) -> str:
    """The markdown table of ``rows``: one line per track, scenario and bank size."""
    oracle = {(r["track"], r["scenario"]): r for r in rows if r["variant"] == "oracle"}
    keys = sorted({(r["track"], r["scenario"], r["bank_size"]) for r in rows if r["variant"] != "oracle"})
    lines = ["| track, scenario, N | Oracle laps [s] | LLA before | LLA after |", "|---|---|---|---|"]
    for track, scen, n in keys:
        o = oracle.get((track, scen))
        otext = " / ".join(f"{t:.3f}" for t in o["lap_times_s"]) + (f", off {o['violation_time_s']:.2f}") if o else "-"
        cells = []
        for v in ("before", "after"):
            sel = [r for r in rows if (r["track"], r["scenario"], r["bank_size"], r["variant"]) == (track, scen, n, v)]
            cells.append(cell_text(sel, o) if sel else "-")
        lines.append(f"| {track} {scen}, {n} | {otext} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tracks", nargs="+", default=["ethz", "ethzmobil"])
    ap.add_argument("--scenarios", nargs="+", default=["paper-exp1", "paper-exp2", "paper-exp3"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--bank-sizes", nargs="+", type=int, default=[20000])
    ap.add_argument("--variants", nargs="+", default=["oracle", "before", "after"],
                    choices=["oracle", "before", "after"])
    ap.add_argument("--laps", type=int, default=3)
    ap.add_argument("--json", help="append one JSON row per race to this file")
    ap.add_argument("--from-json", help="only print the table of the rows in this file")
    a = ap.parse_args(argv)
    if a.from_json:
        with open(a.from_json) as f:
            print(table([json.loads(line) for line in f if line.strip()]))
        return
    rows = []
    for track in a.tracks:
        for scen in a.scenarios:
            if "oracle" in a.variants:
                rows.append(one_race(track, scen, "oracle", 0, a.bank_sizes[0], a.laps))
                _emit(rows[-1], a.json)
            for n in a.bank_sizes:
                for seed in a.seeds:
                    for v in ("before", "after"):
                        if v in a.variants:
                            rows.append(one_race(track, scen, v, seed, n, a.laps))
                            _emit(rows[-1], a.json)
    print(table(rows))


def _emit(row: dict, path: str | None) -> None:
    print(f"{row['track']} {row['scenario']} N={row['bank_size']} {row['variant']} seed {row['seed']}: "
          f"laps {[round(t, 3) for t in row['lap_times_s']]} off {row['violation_time_s']:.2f} "
          f"{row['end_reason']} det {row['detections']} ({row['wall_s']:.0f} s)", flush=True)
    if path:
        with open(path, "a") as f:
            f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
