"""The high-fidelity experiment (issue 16): LLA-MPC, nominal MPC and the Oracle on the full-size TUM
circuits, on the CommonRoad multibody plant (``plant = "commonroad-mb"``), scenario ``linear-decay``.

Each race is written as a run folder (``summary.json``, ``metrics.json``, ``trajectory.png`` coloured
by speed on the circuit map, ``mu.png`` estimate against truth) under ``OUT/runs/``; ``OUT/table.md`` and
``OUT/results.csv`` collect the metrics of every run folder present (runs already there are kept, so
the grid can be grown). Races run one at a time.

Usage: ``python benchmarks/highfidelity_grid.py [--tracks Norisring Spielberg] [--controllers
oracle lla nominal] [--seeds 0 1] [--laps 3] [--out docs/results/high-fidelity]``.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import time
from pathlib import Path

from llampc.experiments.highfidelity import LLA_BANK_SIZE, race_settings
from llampc.experiments.metrics import mu_error_after_change
from llampc.experiments.runner import run_race, write_outputs

SHARED = Path(os.environ.get("LLAMPC_SHARED", "/work/shared"))


def slim(run_dir: Path, trace) -> None:
    """Keep a committed run folder small: the mu error after the change in ``metrics.json``, the
    summary, ``mu.png`` and ``trajectory.png``; not the trace (megabytes) nor ``speed.png``."""
    (run_dir / "metrics.json").write_text(json.dumps({"mu_err_after_2s": mu_error_after_change(trace)}) + "\n")
    for name in ("trace.csv", "speed.png"):
        (run_dir / name).unlink(missing_ok=True)


def row(run_dir: Path) -> dict:
    s = json.loads((run_dir / "summary.json").read_text())
    err = json.loads((run_dir / "metrics.json").read_text())["mu_err_after_2s"]
    return dict(track=s["track"], controller=s["controller"], seed=s["seed"], end=s["end_reason"],
                laps=" ".join(f"{x:.2f}" for x in s["lap_times_s"]), race_s=s["race_time_s"],
                off_track_s=s["violation_time_s"], mean_dev_m=s["mean_deviation_m"],
                step_ms_median=s["step_time_ms"]["median"], step_ms_p99=s["step_time_ms"]["p99"],
                mu_err_after_2s=err, wall_s=s["wall_time_s"])


def write_table(out: Path) -> None:
    rows = [row(d) for d in sorted((out / "runs").iterdir()) if (d / "summary.json").exists()]
    if not rows:
        return
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    fmt = lambda v: "-" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)  # noqa: E731
    lines = ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(rows[0])]
    lines += ["| " + " | ".join(fmt(v) for v in r.values()) + " |" for r in rows]
    (out / "table.md").write_text("\n".join(lines) + "\n")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", nargs="*", default=["Norisring", "Spielberg"])
    ap.add_argument("--controllers", nargs="*", default=["oracle", "lla", "nominal"])
    ap.add_argument("--seeds", type=int, nargs="*", default=[0, 1])
    ap.add_argument("--laps", type=int, default=3)
    ap.add_argument("--bank-size", type=int, default=LLA_BANK_SIZE)
    ap.add_argument("--out", default="docs/results/high-fidelity")
    args = ap.parse_args()
    out = Path(args.out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    for track in args.tracks:
        for controller in args.controllers:
            for seed in args.seeds:
                run_dir = out / "runs" / f"{track}-{controller}-s{seed}"
                if (run_dir / "summary.json").exists():
                    continue
                t0 = time.perf_counter()
                result = run_race(race_settings(SHARED / "tracks" / "tum" / f"{track}.csv", controller, seed, args.laps,
                                                  args.bank_size))
                write_outputs(result, run_dir)
                slim(run_dir, result.trace)
                s = result.summary
                print(f"{track} {controller} s{seed}: {s['end_reason']}, laps {s['lap_times_s']}, off "
                      f"{s['violation_time_s']:.2f} s, wall {time.perf_counter() - t0:.0f} s", flush=True)
                write_table(out)
    write_table(out)


if __name__ == "__main__":
    main()
