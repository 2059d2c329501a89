"""``llampc reproduce``: the paper's experiments as a resumable parallel sweep, with the paper's
tables beside ours, figures and a self-contained HTML report.

Default grid (paper Tables II and III): tracks ETHZ and ETHZMobil (``ethz.csv``, ``ethzmobil.csv``
from ``--tracks-dir``), experiments ``paper-exp1/2/3``, controllers oracle, LLA-MPC N=20000 and
N=10000, APACRace and nominal, LLA-MPC N=20000 under the paper's honest prior with the fit
(``lla20k-prior``), and the Oracle and LLA-MPC N=20000 in the paper's method (the minimum-curvature
reference, the argmin model: columns ``oracle-mc``, ``lla20k-mc``), seeds 0..9, 3 laps. ``--sweep-n`` and ``--sweep-w`` add the MPC-cost
sweeps over the bank size N and the look-back window W (paper-exp1 on ETHZ); ``--sweep-prior`` the sweeps of
mu error and laps over N and W under the paper's honest prior (paper-exp2 on ETHZ). Rerunning the same
command skips finished runs and retries failed ones.

``--suite high-fidelity``: the full-size car on the CommonRoad multibody plant (optional extra
``highfidelity``) on TUM circuits (default Norisring and Spielberg from ``shared/tracks/tum`` or
``--tracks-dir``), controllers oracle, LLA-MPC N=5000 and nominal, scenario linear-decay, seeds
0..K-1 (``--runs``, default 2), 3 laps; into ``OUT/high-fidelity/`` and a section of ``OUT/report.html``
(:mod:`llampc.experiments.hifi_suite`). Same resume, workers, ``--only``, ``--list``, ``--rerun``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from ..errors import ConfigError, TrackError

DEFAULT_TRACKS = ("ethz", "ethzmobil")
DEFAULT_BANK_SIZES = "20000,10000"
SUITES = ("paper", "high-fidelity")


def register(sub) -> None:
    p = sub.add_parser(
        "reproduce", help="reproduce the paper's tables and figures (resumable parallel sweep)",
        description=__doc__.split("\n\n", 1)[1] if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", choices=SUITES, default="paper",
                   help="paper (default: the paper's tables and sweeps) or high-fidelity (the full-size car on "
                        "the multibody plant on TUM circuits, into OUT/high-fidelity/)")
    p.add_argument("--out", type=Path, default=Path("docs/results"), metavar="DIR",
                   help="output folder (default: docs/results); runs go to DIR/runs/<run_id>/")
    p.add_argument("--runs", type=int, metavar="K",
                   help="seeds per cell: 0..K-1 (default 10; --quick: 1; high-fidelity: 2, the Oracle and the "
                        "nominal MPC once, as their seed draws nothing)")
    p.add_argument("--workers", type=int, metavar="J",
                   help=f"parallel races (default: the number of CPUs, here {os.cpu_count()}); 1 = in this process")
    p.add_argument("--only", action="append", metavar="KEY=VALUE[,KEY=VALUE]",
                   help="run only matching runs; keys: track, experiment, scenario, controller (e.g. lla20k, "
                        "or lla for all bank sizes), seed, N, W, group (paper, sweep-n, sweep-w); repeated keys "
                        "or a|b are alternatives, different keys must all match")
    p.add_argument("--quick", action="store_true",
                   help="a small grid in minutes: 1 seed, controllers oracle, LLA-MPC (first bank size), "
                        "APACRace; fewer N and W values in the sweeps")
    p.add_argument("--backend", choices=["local", "ray"], default="local",
                   help="local process pool (default) or Ray (pip install 'llampc[ray]')")
    p.add_argument("--ray-address", metavar="ADDR", help="Ray cluster address (default: start Ray locally)")
    _add_grid_arguments(p)
    p.set_defaults(func=run)


def _add_grid_arguments(p) -> None:
    """The options of ``reproduce`` that add sweeps, choose tracks, laps and settings, and control output."""
    p.add_argument("--sweep-n", action="store_true", help="add the sweep of MPC cost vs bank size N (10..20000)")
    p.add_argument("--sweep-w", action="store_true", help="add the sweep of MPC cost vs look-back window W (1..100)")
    p.add_argument("--sweep-prior", action="store_true",
                   help="add the sweeps of mu error and laps vs N (100..1e6) and W (1..100) under the paper's "
                        "honest prior ([bank] prior = \"paper\"), fixed bank (argmin) and fit side by side "
                        "(ETHZ paper-exp2; at most 3 seeds, N = 1e6: 1 seed)")
    p.add_argument("--no-figures", action="store_true", help="skip the figures (tables and report only)")
    p.add_argument("--gif-frames", type=int, default=100, metavar="F",
                   help="frames of the animated race GIF (default 100; 0 = no GIF)")
    p.add_argument("--tracks", metavar="T1,T2",
                   help="tracks: names of CSV files in --tracks-dir, CSV paths or built-in names "
                        "(default: ethz,ethzmobil; high-fidelity suite: Norisring,Spielberg of shared/tracks/tum)")
    p.add_argument("--tracks-dir", type=Path, metavar="DIR",
                   help="folder of ethz.csv and ethzmobil.csv (default: ../shared/tracks from the current "
                        "folder, then from the repository root)")
    p.add_argument("--laps", type=int, metavar="L", help="laps per race (default 3)")
    p.add_argument("--max-time", dest="max_time", type=float, metavar="S",
                   help="time limit of each race [s] (default: 20 s per lap)")
    p.add_argument("--bank-sizes", metavar="N1,N2",
                   help="bank sizes of the LLA-MPC columns (default: 20000,10000; high-fidelity suite: one, "
                        "default 5000)")
    p.add_argument("--window", type=int, default=10, metavar="W",
                   help="look-back window W [steps] of the table runs (default 10 = 0.2 s)")
    p.add_argument("--config", type=Path, metavar="TOML",
                   help="race settings and [mpc]/[planner]/[bank]/[lookback] tables applied to every run")
    p.add_argument("--rerun", action="store_true", help="rerun finished runs too")
    p.add_argument("--list", action="store_true", help="print the grid with each run's status and exit")
    p.add_argument("--report-only", action="store_true", help="rebuild the report from finished runs, run nothing")


def tracks_dir_candidates(tracks_dir: Path | None) -> list[Path]:
    """Where the paper's track CSV files are looked for: ``--tracks-dir``, else the shared data
    folder's ``tracks/`` (:func:`llampc.tracks.shared_dir`: ``$LLAMPC_SHARED`` or, in a source
    checkout, ``shared/`` beside the repository)."""
    from ..tracks import shared_dir

    if tracks_dir is not None:
        return [Path(tracks_dir)]
    shared = shared_dir()
    return [] if shared is None else [shared / "tracks"]


def resolve_tracks(names: list[str], tracks_dir: Path | None) -> dict[str, str]:
    """``{short name: CSV path or built-in name}`` for ``--tracks`` (errors name what is missing)."""
    from ..tracks import list_tracks

    if tracks_dir is not None and not Path(tracks_dir).is_dir():
        raise TrackError(f"--tracks-dir {tracks_dir}: not a folder")
    out = {}
    for name in names:
        if name in list_tracks():
            out[name] = name
            continue
        if name.endswith(".csv") or "/" in name or os.sep in name:
            p = Path(name)
            if not p.is_file():
                raise TrackError(f"--tracks {name}: file not found")
            out[p.stem] = str(p.resolve())
            continue
        tried = tracks_dir_candidates(tracks_dir)
        for d in tried:
            if (d / f"{name}.csv").is_file():
                out[name] = str((d / f"{name}.csv").resolve())
                break
        else:
            where = ", ".join(str(d.resolve()) for d in tried) or "no shared data folder (LLAMPC_SHARED is not set)"
            raise TrackError(f"track {name!r}: {name}.csv not found in {where}"
                             f" (pass --tracks-dir DIR, the folder of the paper's ethz.csv and ethzmobil.csv;"
                             f" built-in tracks: {', '.join(list_tracks())})")
    return out


def _ints(text: str, what: str) -> list[int]:
    try:
        vals = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"{what} {text!r}: expected comma-separated integers") from None
    if not vals or any(v < 1 for v in vals):
        raise ConfigError(f"{what} {text!r}: expected integers >= 1")
    return vals


def _paper_defaults(args) -> None:
    """Fill the options whose default depends on the suite with the paper suite's."""
    if args.tracks is None:
        args.tracks = ",".join(DEFAULT_TRACKS)
    if args.bank_sizes is None:
        args.bank_sizes = DEFAULT_BANK_SIZES


def build_grid(args) -> list:
    """The grid of the command line (before ``--only``)."""
    from ..experiments import sweep as sw

    _paper_defaults(args)
    tracks = resolve_tracks([t.strip() for t in args.tracks.split(",") if t.strip()], args.tracks_dir)
    if not tracks:
        raise ConfigError("--tracks: no track given")
    runs = args.runs if args.runs is not None else (1 if args.quick else sw.PAPER_SEEDS)
    if runs < 1:
        raise ConfigError(f"--runs {runs}: must be >= 1")
    seeds = range(runs)
    laps = args.laps if args.laps is not None else sw.PAPER_LAPS
    if laps < 1:
        raise ConfigError(f"--laps {laps}: must be >= 1")
    if args.window < 1:
        raise ConfigError(f"--window {args.window}: must be >= 1")
    bank_sizes = _ints(args.bank_sizes, "--bank-sizes")
    base, tables = {}, {}
    if args.config is not None:
        import dataclasses

        from ..experiments.runner import load_config

        settings, tables = load_config(args.config)
        base = {k: v for k, v in dataclasses.asdict(settings).items()
                if k not in ("track", "controller", "scenario", "laps", "seed", "bank_size", "window")}
    if args.max_time is not None:
        if args.max_time < 0:
            raise ConfigError(f"--max-time {args.max_time}: must be >= 0")
        base["max_time"] = float(args.max_time)
    ctrls = sw.paper_controllers(bank_sizes, min_curvature=not args.quick, honest_prior=not args.quick)
    if args.quick:
        ctrls = tuple(c for c in ctrls if c.key in ("oracle", sw.lla_key(bank_sizes[0]), "apacrace"))
    grid = sw.paper_grid(tracks, seeds, controllers=ctrls, laps=laps, window=args.window, base=base, tables=tables)
    sweep_track = ("ethz", tracks["ethz"]) if "ethz" in tracks else next(iter(tracks.items()))
    if args.sweep_n:
        ns = sw.SWEEP_N_QUICK if args.quick else sw.SWEEP_N_VALUES
        grid += sw.sweep_n_grid(sweep_track, seeds, ns, laps=laps, window=args.window, base=base, tables=tables)
    if args.sweep_w:
        ws = sw.SWEEP_W_QUICK if args.quick else sw.SWEEP_W_VALUES
        grid += sw.sweep_w_grid(sweep_track, seeds, ws, bank_size=max(bank_sizes), laps=laps, base=base,
                                tables=tables)
    if args.sweep_prior:
        quick = dict(ns=sw.PRIOR_SWEEP_N_QUICK, ws=sw.PRIOR_SWEEP_W_QUICK) if args.quick else {}
        grid += sw.prior_sweep_grid(sweep_track, range(min(runs, sw.PRIOR_SWEEP_SEEDS)), bank_size=bank_sizes[0],
                                    laps=laps, window=args.window, base=base, tables=tables, **quick)
    return sw.dedupe(grid)


def run(args) -> int:
    """``llampc reproduce``: the suite of ``--suite`` (the paper's by default)."""
    return run_highfidelity(args) if getattr(args, "suite", "paper") == "high-fidelity" else run_paper(args)


def run_paper(args) -> int:
    from ..experiments import sweep as sw
    from ..experiments.report import write_report

    grid = build_grid(args)
    grid = sw.filter_grid(grid, sw.parse_filters(args.only))
    out = args.out
    if args.list:
        return _list_grid(sw.dedupe(grid, across_groups=True), out)
    workers = _workers(args)
    if args.gif_frames < 0:
        raise ConfigError(f"--gif-frames {args.gif_frames}: must be >= 0")
    extra = dict(_manifest_extra(args, workers), quick=bool(args.quick))
    failed_now = []
    if not args.report_only:
        print(f"llampc reproduce: {len(sw.dedupe(grid, across_groups=True))} runs into {out}/runs ({args.backend}, {workers} worker"
              f"{'s' if workers != 1 else ''})", file=sys.stderr)
        outcome = _run_grid(grid, out, args, workers)
        if outcome is None:
            return 130
        failed_now = outcome.failed
        extra["sweep_wall_s"] = outcome.wall_s
    paths = write_report(grid, out, figures=not args.no_figures, gif=args.gif_frames > 0,
                         gif_frames=max(args.gif_frames, 1), command=sys.argv, extra=extra)
    print(f"report: {paths.report_html}\ntables: {paths.tables_md}\nresults: {paths.results_csv}")
    from ..experiments.report import load_runs

    counts = {k: 0 for k in ("done", "failed", "missing")}
    recs = {r.spec.run_id: r for r in load_runs(grid, out)}
    for r in recs.values():
        counts[r.status] += 1
    if counts["failed"] or counts["missing"]:
        print(f"{counts['failed']} failed and {counts['missing']} missing runs of {len(recs)}", file=sys.stderr)
    return 1 if failed_now or counts["failed"] else 0


def _list_grid(grid, folder) -> int:
    """``--list``: each run's status and id, then the count."""
    from ..experiments import sweep as sw

    for spec in grid:
        print(f"{sw.run_status(folder, spec):8s} {spec.run_id}")
    print(f"{len(grid)} runs")
    return 0


def _workers(args) -> int:
    """``--workers`` (default: the CPU count), checked."""
    workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
    if workers < 1:
        raise ConfigError(f"--workers {workers}: must be >= 1")
    return workers


def _manifest_extra(args, workers: int) -> dict:
    """What the manifest records of the command line: backend, workers and every argument."""
    return {"backend": args.backend, "workers": workers,
            "arguments": {k: (v if isinstance(v, (int, float, bool, type(None))) else str(v))
                          for k, v in vars(args).items() if k != "func"}}


def _run_grid(grid, folder, args, workers: int, run_fn=None):
    """Run ``grid`` into ``folder`` (the sweep's resume, workers and backend) and print what ran; the
    sweep's outcome, or None when interrupted (finished runs are kept)."""
    from ..experiments import sweep as sw

    try:
        outcome = sw.run_sweep(grid, folder, run_fn=run_fn, workers=workers, backend=args.backend,
                               ray_address=args.ray_address, rerun=args.rerun)
    except KeyboardInterrupt:
        print(f"llampc reproduce: interrupted; finished runs are kept in {folder}/runs, "
              f"rerun the same command to resume", file=sys.stderr)
        return None
    print(f"{len(outcome.ran)} runs now ({len(outcome.ran) - len(outcome.failed)} done, "
          f"{len(outcome.failed)} failed), {len(outcome.skipped)} already done, "
          f"{outcome.wall_s:.0f} s", file=sys.stderr)
    for rid in outcome.failed[:10]:
        print(f"  failed {rid}: {outcome.errors.get(rid)} (see {folder}/runs/{rid}/error.json)", file=sys.stderr)
    return outcome


# -- --suite high-fidelity ---------------------------------------------------------------------------
def highfidelity_grid(args) -> list:
    """The high-fidelity suite's grid of the command line (before ``--only``)."""
    from ..experiments import hifi_suite as hs

    for flag, given in (("--quick", args.quick), ("--sweep-n", args.sweep_n), ("--sweep-w", args.sweep_w),
                        ("--sweep-prior", args.sweep_prior), ("--config", args.config is not None)):
        if given:
            raise ConfigError(f"{flag} is an option of the paper suite, not of --suite high-fidelity")
    circuits = hs.resolve_circuits([t.strip() for t in (args.tracks or ",".join(hs.DEFAULT_TRACKS)).split(",")
                                    if t.strip()], args.tracks_dir)
    runs = args.runs if args.runs is not None else hs.DEFAULT_RUNS
    laps = args.laps if args.laps is not None else hs.DEFAULT_LAPS
    if runs < 1 or laps < 1:
        raise ConfigError(f"--runs {runs}, --laps {laps}: must be >= 1")
    sizes = _ints(args.bank_sizes, "--bank-sizes") if args.bank_sizes else [hs.DEFAULT_BANK_SIZE]
    if len(sizes) != 1:
        raise ConfigError(f"--bank-sizes {args.bank_sizes}: the high-fidelity suite takes one bank size")
    overrides = {}
    if args.max_time is not None:
        if args.max_time < 0:
            raise ConfigError(f"--max-time {args.max_time}: must be >= 0")
        overrides["max_time"] = float(args.max_time)
    return hs.suite_grid(circuits, range(runs), laps=laps, bank_size=sizes[0], overrides=overrides)


def run_highfidelity(args) -> int:
    """``llampc reproduce --suite high-fidelity``: the paper suite's sweep on the suite's grid."""
    from ..experiments import hifi_suite as hs
    from ..experiments import sweep as sw

    grid = sw.filter_grid(highfidelity_grid(args), sw.parse_filters(args.only))
    folder = hs.suite_folder(args.out)
    if args.list:
        return _list_grid(grid, folder)
    workers = _workers(args)
    extra = _manifest_extra(args, workers)
    failed_now = []
    if not args.report_only:
        hs.require_extra()
        print(f"llampc reproduce --suite high-fidelity: {len(grid)} runs into {folder}/runs ({args.backend}, "
              f"{workers} worker{'s' if workers != 1 else ''})", file=sys.stderr)
        outcome = _run_grid(grid, folder, args, workers, run_fn=hs.run_fn(folder))
        if outcome is None:
            return 130
        failed_now = outcome.failed
        extra["sweep_wall_s"] = outcome.wall_s
    paths = hs.write_suite_report(grid, args.out, figures=not args.no_figures, command=sys.argv, extra=extra)
    print(f"report: {paths.report_html}\ntable: {paths.table_md}\nresults: {paths.results_csv}")
    return 1 if failed_now else 0
