"""``llampc track``: list the built-in tracks, show a track's planning figures, plot its race line.

``llampc track list``; ``llampc track show TRACK [--json] [--margin M]``;
``llampc track plot TRACK [--out FILE|DIR] [--mu MU]``;
``llampc track export TRACK --out FILE.csv [--margin M] [--mu MU] [--reference min-curvature|min-time]``.
TRACK is a built-in name or a CSV path. Planning goes through the on-disk cache
(:func:`llampc.planning.plan_track`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import LlampcInputError

SHOW_MUS = (0.5, 0.7, 0.909, 1.0)
"""Friction values whose planned lap times ``show`` prints."""
EXPORT_COLUMNS = ("s_m", "x_m", "y_m", "psi_rad", "kappa_radpm", "vx_mps")
"""Columns of ``llampc track export``."""


def register(sub) -> None:
    p = sub.add_parser("track", help="list, show or plot tracks and their race lines",
                       description="Tracks: list the built-in ones, show a track's race-line and "
                                   "speed-profile figures, plot its race line coloured by speed.")
    tsub = p.add_subparsers(dest="track_command", metavar="ACTION")
    pl = tsub.add_parser("list", help="list the built-in tracks")
    pl.set_defaults(func=_list)
    ps = tsub.add_parser("show", help="print a track's figures (length, widths, race line, lap times)")
    ps.add_argument("track", metavar="TRACK", help="built-in name or CSV path")
    ps.add_argument("--json", action="store_true", help="print one JSON object")
    ps.add_argument("--margin", type=float, default=None, metavar="M",
                    help="clearance of the race line to each border [m] (e.g. 0.62 on a full-size "
                         "circuit, TUM's) [default: the planner's, 0.04, for the 1:43 car]")
    ps.set_defaults(func=_show)
    pp = tsub.add_parser("plot", help="plot borders, centre line and race line coloured by speed")
    pp.add_argument("track", metavar="TRACK", help="built-in name or CSV path")
    pp.add_argument("--out", default=None, metavar="FILE|DIR",
                    help="output figure, a file name ending in .png, .pdf or .svg, or an existing "
                         "folder (then DIR/TRACKNAME.png); missing parent folders are created "
                         "[default: TRACKNAME.png in the current folder]")
    pp.add_argument("--mu", type=float, default=0.909, help="friction of the speed colouring (default 0.909)")
    pp.set_defaults(func=_plot)
    pe = tsub.add_parser("export", help="write the reference (path and planned speed) as CSV, one row per node",
                         description="Write the planner's reference at friction MU: columns "
                                     + ",".join(EXPORT_COLUMNS) + ".")
    pe.add_argument("track", metavar="TRACK", help="built-in name or CSV path")
    pe.add_argument("--out", required=True, metavar="FILE.csv", help="output CSV file (written atomically)")
    pe.add_argument("--margin", type=float, default=None, metavar="M",
                    help="clearance of the line (min-curvature) or of the car body (min-time) to each "
                         "border [m] [default: the planner's]")
    pe.add_argument("--mu", type=float, default=0.909, help="friction of the speed (default 0.909)")
    pe.add_argument("--reference", choices=("min-curvature", "min-time"), default="min-curvature",
                    help="the reference to export (default min-curvature)")
    pe.set_defaults(func=_export)
    p.set_defaults(func=lambda args: (p.print_help(), 0)[1])


def _list(args) -> int:
    from ..tracks import DEFAULT_TRACK, list_tracks

    for name in list_tracks():
        print(name + ("  (default)" if name == DEFAULT_TRACK else ""))
    return 0


def _margin_settings(margin: float | None):
    """Planning settings with the race line's clearance ``margin`` [m] (None: the defaults)."""
    from ..planning import PlanningSettings, RaceLineSettings

    if margin is None:
        return None
    if not (np.isfinite(margin) and margin >= 0):
        raise LlampcInputError(f"--margin {margin}: must be a finite number >= 0")
    return PlanningSettings(raceline=RaceLineSettings(margin=margin))


def track_summary(track, mus=SHOW_MUS, margin: float | None = None) -> dict:
    """The figures ``llampc track show`` prints, as a plain dict; ``margin``: the race line's
    clearance to each border [m] (default: the planner's)."""
    from ..planning import centre_line, min_border_distance, plan_track

    raceline, library = plan_track(track, _margin_settings(margin), progress=True)
    left, right = track.border_polylines()
    width = np.asarray(track.w_left) + np.asarray(track.w_right)
    return {
        "name": track.name,
        "length_m": float(track.length),
        "min_width_m": float(width.min()),
        "raceline_length_m": raceline.length,
        "raceline_min_margin_m": min_border_distance(raceline.xy, left, right),
        "raceline_curvature_cost": raceline.curvature_cost,
        "centerline_curvature_cost": centre_line(track.centre, raceline.ds).curvature_cost,
        "planned_lap_time_s": {f"{mu:g}": float(library.lap_time(mu)) for mu in mus},
        "planned_top_speed_mps": float(np.max(library.speed(0.909))),
    }


def _show(args) -> int:
    from ..tracks import load_track

    summary = track_summary(load_track(args.track), margin=args.margin)
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    for k, v in summary.items():
        if isinstance(v, dict):
            print(f"{k}: " + ", ".join(f"mu={m}: {t:.3f}" for m, t in v.items()))
        elif isinstance(v, float):
            print(f"{k}: {v:.4f}")
        else:
            print(f"{k}: {v}")
    return 0


def track_figure(track, mu: float = 0.909):
    """The figure of ``llampc track plot``: borders, centre line, the race line coloured by the
    planned speed at friction ``mu``, the start and the driving direction; axes in metres."""
    from matplotlib.collections import LineCollection

    from ..experiments.plots import colorbar, draw_track, mark_start, pyplot
    from ..planning import plan_track

    raceline, library = plan_track(track, progress=True)
    fig, ax = pyplot().subplots(figsize=(8, 7))
    draw_track(ax, track)
    xy = np.vstack([raceline.xy, raceline.xy[:1]])
    lc = LineCollection(np.stack([xy[:-1], xy[1:]], axis=1), cmap="viridis", linewidths=2.0, zorder=3)
    lc.set_array(library.speed(mu))
    ax.add_collection(lc)
    mark_start(ax, raceline.xy, track.centre[0])
    colorbar(fig, ax, lc, f"planned speed [m/s] at mu = {mu:g}")
    ax.set_title(f"{track.name}: race line {raceline.length:.2f} m, "
                 f"lap {library.lap_time(mu):.2f} s at mu = {mu:g}")
    ax.legend(loc="best", fontsize=8)
    return fig


def _plot(args) -> int:
    from ..experiments.outputs import atomic_write, check_output
    from ..experiments.plots import pyplot
    from ..tracks import load_track

    track = load_track(args.track)
    out = check_output(args.out or Path("."), figure_name=f"{track.name}.png")
    fig = track_figure(track, args.mu)
    try:
        atomic_write(out, lambda f: fig.savefig(f, format=out.suffix[1:].lower(), dpi=120,
                                                bbox_inches="tight"))
    except OSError as e:
        raise LlampcInputError(f"--out {out}: cannot write: {e.strerror or e}") from None
    finally:
        pyplot().close(fig)
    print(out)
    return 0


def reference_rows(track, reference: str = "min-curvature", mu: float = 0.909, margin: float | None = None) -> dict:
    """The columns :data:`EXPORT_COLUMNS` of the planner's reference on ``track`` at friction ``mu``."""
    from ..planning import plan_track
    from ..planning.mintime import plan_reference, raceline_of
    from ..planning.reference import PlannerSettings

    if reference == "min-time":
        ps = PlannerSettings(reference="min-time", **({} if margin is None else {"allowance": margin}))
        _, library = plan_reference(track, ps, progress=True)
        line = raceline_of(library, mu)
        v = library.speed(mu)
    else:
        line, library = plan_track(track, _margin_settings(margin), progress=True)
        v = library.speed(mu)
    return dict(zip(EXPORT_COLUMNS, (line.s, line.xy[:, 0], line.xy[:, 1], line.psi, line.kappa, v), strict=True))


def _export(args) -> int:
    from ..experiments.outputs import write_csv
    from ..tracks import load_track

    out = Path(args.out)
    if out.suffix.lower() != ".csv":
        raise LlampcInputError(f"--out {out}: must be a .csv file")
    if out.is_dir():
        raise LlampcInputError(f"--out {out}: is a folder, not a file")
    if not out.parent.is_dir():
        raise LlampcInputError(f"--out {out}: the folder {out.parent} does not exist")
    if args.margin is not None and not (args.margin >= 0):
        raise LlampcInputError(f"--margin {args.margin}: must be >= 0")
    if not (np.isfinite(args.mu) and args.mu > 0):
        raise LlampcInputError(f"--mu {args.mu}: must be > 0")
    cols = reference_rows(load_track(args.track), args.reference, args.mu, args.margin)
    try:
        write_csv(out, {k: np.asarray(v, float) for k, v in cols.items()})
    except OSError as e:
        raise LlampcInputError(f"--out {out}: cannot write: {e.strerror or e}") from None
    print(out)
    return 0
