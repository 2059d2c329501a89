"""``llampc race``: one closed-loop race, writing summary.json, trace.csv and plots.

The options' help texts and shown defaults come from the :class:`RaceSettings` fields they set,
so they cannot drift from the settings themselves.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from ..errors import ConfigError, LlampcInputError
from ..experiments.runner import CONTROLLERS, RaceSettings

# CLI option -> (RaceSettings field, extra argparse keywords); the options override the config file
_OPTIONS = {
    "--track": ("track", dict(metavar="NAME|FILE")),
    "--controller": ("controller", dict(choices=CONTROLLERS)),
    "--scenario": ("scenario", dict(metavar="NAME")),
    "--laps": ("laps", dict(metavar="L")),
    "--bank-size": ("bank_size", dict(metavar="N")),
    "--window": ("window", dict(metavar="W")),
    "--horizon": ("horizon", dict(metavar="H")),
    "--seed": ("seed", dict(metavar="S")),
    "--speed-scale": ("speed_scale", dict(metavar="F")),
    "--max-time": ("max_time", dict(metavar="SECONDS")),
    "--state-noise": ("state_noise", dict(type=float, nargs=6,
                                          metavar=("SX", "SY", "SPSI", "SVX", "SVY", "SOMEGA"))),
    "--mu-top-k": ("mu_top_k", dict(metavar="K")),
    "--model-top-k": ("model_top_k", dict(metavar="K")),
    "--bank-backend": ("bank_backend", dict(choices=("auto", "c", "numpy32", "numpy64"))),
    "--mpc-solver": ("mpc_solver", dict(choices=("rti", "sqp", "ipopt"))),
    "--plant": ("plant", dict(choices=("orca", "commonroad-mb"))),
}

OUT_HELP = ("run folder; it holds one run's outputs only: they are written into a new sibling folder "
            "that replaces it when complete (also after Ctrl-C, with the partial results), the previous "
            "run staying intact until then; an existing folder holding other files is refused "
            "[default: runs/<track>-<controller>-<scenario>-s<seed>]")


def shown_default(value) -> str:
    """How ``--help`` shows a setting's default: ``''`` for an empty string, ``none`` for None."""
    if value is None:
        return "none"
    if isinstance(value, str):
        return value or "''"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def _add_setting_options(p) -> None:
    fields = {f.name: f for f in dataclasses.fields(RaceSettings)}
    for option, (name, kw) in _OPTIONS.items():
        f = fields[name]
        kw = dict(kw)
        if "choices" not in kw and "type" not in kw:
            kw["type"] = type(f.default)
        doc = f.metadata["doc"].replace("%", "%%")
        p.add_argument(option, dest=name, help=f"{doc} [default: {shown_default(f.default)}]", **kw)


def register(sub) -> None:
    config_only = [f.name for f in dataclasses.fields(RaceSettings)
                   if f.name not in {n for n, _ in _OPTIONS.values()}]
    p = sub.add_parser("race", help="race one controller (default: LLA-MPC on the default built-in track)",
                       description="Race a controller for a number of laps and write summary.json, "
                                   "trace.csv and plots into --out.",
                       epilog=f"The other race settings ({', '.join(config_only)}) and the [mpc], "
                              "[planner], [bank], [lookback], [scenario], [apacrace], [estimator] tables are set "
                              "in the --config file; options given here override it.")
    _add_setting_options(p)
    p.add_argument("--config", type=Path, metavar="FILE.toml",
                   help="TOML file with race settings and [mpc]/[planner]/[bank]/[lookback]/[scenario]/"
                        "[apacrace]/[estimator] tables [default: none]")
    p.add_argument("--out", type=Path, metavar="DIR", help=OUT_HELP)
    p.add_argument("--no-plots", action="store_true", help="skip the plots")
    p.add_argument("--list-scenarios", action="store_true", help="list the friction scenarios and exit")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def _settings(args) -> tuple[RaceSettings, dict]:
    """The race settings: the config file's (or the defaults), overridden by the options given."""
    from ..experiments.runner import load_config

    base, tables = load_config(args.config) if args.config is not None else (RaceSettings(), {})
    overrides = {name: getattr(args, name) for name, _ in _OPTIONS.values()
                 if getattr(args, name, None) is not None}
    try:
        return dataclasses.replace(base, **overrides), tables
    except ConfigError as e:
        raise ConfigError(f"command line: {e}") from None


def _schedule(settings, tables, track):
    """The friction schedule and scenario name the race will use (as :func:`run_race` picks them)."""
    from ..simulation import scenario_from_config, scenario_from_name

    if "scenario" in tables:
        schedule = scenario_from_config(tables["scenario"])
        return schedule, schedule.name or tables["scenario"].get("kind", "custom")
    return scenario_from_name(settings.scenario, track.name), settings.scenario


def friction_never_changes(settings, schedule, track_length: float) -> str | None:
    """Why the global friction change of ``schedule`` cannot start before the race ends, or ``None``.

    The race ends when ``settings.laps`` laps are completed or at ``settings.time_limit_on(track_length)``; an onset
    ``lap>=N`` with ``N >= laps`` (the default ``sudden``/``gradual`` with ``--laps 1``), ``t>=T``
    with ``T >= time_limit_on(track_length)`` or ``s>=S`` with ``S >= laps x length`` is never reached.
    """
    if schedule.kind == "constant":
        return None
    on = schedule.onset_condition
    end = {"lap": (settings.laps, f"the race ends when lap {settings.laps} is completed",
                   f"--laps {int(on.value) + 1} or more"),
           "t": (settings.time_limit_on(track_length), f"the time limit is {settings.time_limit_on(track_length):g} s",
                 "a larger --max-time"),
           "s": (settings.laps * track_length, f"{settings.laps} lap(s) are {settings.laps * track_length:.1f} m",
                 "more --laps")}[on.variable]
    if on.value < end[0]:
        return None
    return (f"the friction change of scenario {schedule.name or schedule.kind!r} starts at {on} but "
            f"{end[1]}: the friction never changes in this race (use {end[2]}, or a scenario that "
            f"starts earlier; see --list-scenarios)")


def _race(settings, tables, track, out):
    """Run the race; a stopped race (Ctrl-C, an exception) still writes its partial results to
    ``out`` (``partial: true``, ``end_reason`` ``"interrupted"`` / ``"error: ..."``) and re-raises."""
    from ..experiments.runner import RaceFailed, RaceInterrupted, run_race

    try:
        return run_race(settings, tables, progress=True, track=track)
    except (RaceInterrupted, RaceFailed) as e:
        _write(e.result, out, plots=False)
        print(f"llampc: partial results ({e.result.summary['end_reason']}) in {out}/", file=sys.stderr)
        cause = e.__cause__
        if isinstance(cause, LlampcInputError):  # bad input found mid-race: one line, exit 2
            raise cause from None
        raise


def _write(result, out, plots: bool) -> None:
    from ..experiments.runner import write_outputs

    try:
        write_outputs(result, out, plots=plots)
    except OSError as e:
        raise LlampcInputError(f"cannot write the results to {out}/: {e.strerror or e}") from None


def _print_summary(s: dict, out: Path) -> None:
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


def _list_scenarios() -> int:
    from ..simulation import describe_scenarios

    for name, text in describe_scenarios().items():
        print(f"{name:12s} {text}")
    return 0


def run(args: argparse.Namespace) -> int:
    """Check the settings and the output folder, warn when the friction never changes, race, write
    the results; exit code 0 when the laps were completed, else 1 (Ctrl-C: 130, see :func:`_race`)."""
    from ..experiments.outputs import check_output
    from ..tracks import DEFAULT_TRACK, load_track

    if args.list_scenarios:
        return _list_scenarios()
    settings, tables = _settings(args)
    track = load_track(settings.track or DEFAULT_TRACK)
    schedule, scenario = _schedule(settings, tables, track)
    default_out = Path("runs") / f"{track.name}-{settings.controller}-{scenario}-s{settings.seed}"
    out = check_output(args.out or default_out, option="--out" if args.out else "run folder")
    warning = friction_never_changes(settings, schedule, track.length)
    if warning:
        print(f"llampc: warning: {warning}", file=sys.stderr)
    result = _race(settings, tables, track, out)
    _write(result, out, plots=not args.no_plots)
    if args.json:
        print(json.dumps(result.summary, indent=2, default=str))
    else:
        _print_summary(result.summary, out)
    return 0 if result.summary["end_reason"] == "laps_completed" else 1
