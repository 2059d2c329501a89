"""``llampc race``: one closed-loop race, writing summary.json, trace.csv and plots."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from ..errors import ConfigError, LlampcInputError

# CLI option -> RaceSettings field (the options override the config file)
_OPTIONS = {
    "track": "track", "controller": "controller", "scenario": "scenario", "laps": "laps",
    "bank_size": "bank_size", "window": "window", "horizon": "horizon", "seed": "seed",
    "speed_scale": "speed_scale", "max_time": "max_time", "state_noise": "state_noise",
    "bank_backend": "bank_backend", "mpc_solver": "mpc_solver", "mu_top_k": "mu_top_k",
}


def register(sub) -> None:
    p = sub.add_parser("race", help="race one controller (default: LLA-MPC on the default built-in track)",
                       description="Race a controller for a number of laps and write summary.json, "
                                   "trace.csv and plots into --out.")
    p.add_argument("--track", help="built-in track name or CSV file (default: the default built-in track)")
    p.add_argument("--controller", choices=["lla", "oracle", "nominal", "apacrace"])
    p.add_argument("--scenario", help="friction scenario (default: sudden, after lap 1)")
    p.add_argument("--laps", type=int)
    p.add_argument("--bank-size", dest="bank_size", type=int, metavar="N")
    p.add_argument("--window", type=int, metavar="W")
    p.add_argument("--horizon", type=int, metavar="H")
    p.add_argument("--seed", type=int)
    p.add_argument("--speed-scale", dest="speed_scale", type=float)
    p.add_argument("--max-time", dest="max_time", type=float, help="time limit [s]")
    p.add_argument("--state-noise", dest="state_noise", type=float, nargs=6,
                   metavar=("SX", "SY", "SPSI", "SVX", "SVY", "SOMEGA"),
                   help="std. dev. of Gaussian noise added to the observed state")
    p.add_argument("--mu-top-k", dest="mu_top_k", type=int, metavar="K",
                   help="lla: friction estimate from the mean mu of the K best models of the window")
    p.add_argument("--bank-backend", dest="bank_backend", choices=["auto", "c", "numpy32", "numpy64"])
    p.add_argument("--mpc-solver", dest="mpc_solver", choices=["rti", "sqp", "ipopt"])
    p.add_argument("--config", type=Path, help="TOML file with race settings and [mpc]/[planner]/"
                                               "[bank]/[lookback]/[scenario] tables")
    p.add_argument("--out", type=Path, help="output folder (default: runs/<track>-<controller>-<scenario>-s<seed>)")
    p.add_argument("--no-plots", action="store_true", help="skip the plots")
    p.add_argument("--list-scenarios", action="store_true", help="list the friction scenarios and exit")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def _write(result, out, plots: bool) -> None:
    from ..experiments.runner import write_outputs

    try:
        write_outputs(result, out, plots=plots)
    except OSError as e:
        raise LlampcInputError(f"cannot write the results to {out}/: {e.strerror or e}") from None


def run(args) -> int:
    """Run the race. Ctrl-C or an exception mid-race still writes the partial trace and a summary
    with ``partial: true`` (``end_reason`` ``"interrupted"`` / ``"error: ..."``), then re-raises
    (the console script exits 130 on Ctrl-C)."""
    from ..experiments.runner import RaceFailed, RaceInterrupted, RaceSettings, load_config, run_race

    if args.list_scenarios:
        from ..simulation import describe_scenarios

        for name, text in describe_scenarios().items():
            print(f"{name:12s} {text}")
        return 0
    if args.config is not None:
        base, tables = load_config(args.config)
    else:
        base, tables = RaceSettings(), {}
    overrides = {f: getattr(args, o) for o, f in _OPTIONS.items() if getattr(args, o, None) is not None}
    try:
        settings = dataclasses.replace(base, **overrides)
    except ConfigError as e:
        raise ConfigError(f"command line: {e}") from None
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        raise LlampcInputError(f"--out {args.out}: exists and is not a folder")

    def out_dir(s):
        return args.out or Path("runs") / f"{s['track']}-{s['controller']}-{s['scenario']}-s{s['seed']}"

    try:
        result = run_race(settings, tables, progress=True)
    except (RaceInterrupted, RaceFailed) as e:
        out = out_dir(e.result.summary)
        _write(e.result, out, plots=False)
        print(f"llampc: partial results ({e.result.summary['end_reason']}) in {out}/", file=sys.stderr)
        cause = e.__cause__
        if isinstance(cause, LlampcInputError):  # bad input found mid-race: one line, exit 2
            raise cause from None
        raise
    s = result.summary
    out = out_dir(s)
    _write(result, out, plots=not args.no_plots)
    if args.json:
        print(json.dumps(s, indent=2, default=str))
    else:
        laps = ", ".join(f"{t:.2f}" for t in s["lap_times_s"]) or "none"
        st = s["step_time_ms"]
        med = "n/a" if st["median"] is None else f"{st['median']:.2f}"
        p99 = "n/a" if st["p99"] is None else f"{st['p99']:.2f}"
        print(f"{s['controller']} on {s['track']} ({s['scenario']}): laps {s['laps_completed']}/"
              f"{s['laps_target']} [{laps}] s, off track {s['violation_time_s']:.2f} s, "
              f"mean deviation {s['mean_deviation_m'] or float('nan'):.3f} m, step {med} ms median / "
              f"{p99} ms p99, mu error {s['mu_abs_error_mean'] or float('nan'):.3f}, "
              f"solver failures {s['solver_failures']}, rejected samples {s['rejected_samples']}, "
              f"end: {s['end_reason']}")
        print(f"results in {out}/")
    return 0 if s["end_reason"] == "laps_completed" else 1
