"""Plots of one race (matplotlib, Agg backend; no display needed).

Each ``*_figure`` function builds and returns a :class:`matplotlib.figure.Figure` (the caller
saves and closes it); :func:`race_plots` writes the three figures of a run folder.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

PLOT_FILES = ("trajectory.png", "mu.png", "speed.png")
"""The files :func:`race_plots` writes."""


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend (unless a backend was chosen already)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


_plt = pyplot  # the name experiments.report uses


def draw_track(ax, track, raceline=None):
    """Borders, dashed centre line and (optionally) a faint race line, equal aspect, axes in metres."""
    left, right = track.border_polylines()
    for b in (left, right):
        b = np.vstack([b, b[:1]])
        ax.plot(b[:, 0], b[:, 1], color="0.2", lw=1.0)
    c = np.vstack([track.centre, track.centre[:1]])
    ax.plot(c[:, 0], c[:, 1], color="0.6", lw=0.6, ls="--", label="centre line")
    if raceline is not None:
        r = np.vstack([raceline.xy, raceline.xy[:1]])
        ax.plot(r[:, 0], r[:, 1], color="tab:blue", lw=0.6, alpha=0.6, label="race line")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def mark_start(ax, line, start) -> None:
    """A ``start`` marker at point ``start`` and an arrow showing the driving direction along the
    closed polyline ``line`` (``(M, 2)``, in driving order) from its point nearest ``start``."""
    line = np.asarray(line, float)
    start = np.asarray(start, float)
    ax.plot(start[0], start[1], "o", ms=7, mfc="white", mec="k", mew=1.2, zorder=6, label="start")
    ds = np.linalg.norm(np.diff(line, axis=0, append=line[:1]), axis=1)
    i0 = int(np.argmin(np.linalg.norm(line - start, axis=1)))
    arc = np.cumsum(np.roll(ds, -i0))                      # arc length from line[i0] onwards
    k = int(np.searchsorted(arc, 0.06 * arc[-1]))          # ~6 % of a lap ahead
    tip = line[(i0 + k + 1) % len(line)]
    ax.annotate("", xy=tip, xytext=line[i0], zorder=6,
                arrowprops=dict(arrowstyle="-|>", color="tab:red", lw=1.8, mutation_scale=14))


def colorbar(fig, ax, mappable, label: str):
    """A colour bar exactly as tall as ``ax`` (an equal-aspect track plot leaves it shorter than the
    figure)."""
    from mpl_toolkits.axes_grid1 import make_axes_locatable

    cax = make_axes_locatable(ax).append_axes("right", size="3.5%", pad=0.12)
    return fig.colorbar(mappable, cax=cax, label=label)


def trajectory_plot(ax, track, raceline, trace, title=""):
    """The driven path coloured by speed over the track, the race line dashed on top of it, the
    start and the driving direction, off-track samples as red crosses; returns the path's
    :class:`~matplotlib.collections.LineCollection` (for a colour bar)."""
    from matplotlib.collections import LineCollection

    draw_track(ax, track)
    xy = np.column_stack([trace["x"], trace["y"]])
    v = np.hypot(trace["vx"], trace["vy"])
    seg = np.stack([xy[:-1], xy[1:]], axis=1)
    lc = LineCollection(seg, cmap="viridis", linewidths=1.6, zorder=2)
    lc.set_array(0.5 * (v[:-1] + v[1:]))
    ax.add_collection(lc)
    if raceline is not None:
        r = np.vstack([raceline.xy, raceline.xy[:1]])
        ax.plot(r[:, 0], r[:, 1], color="k", lw=0.7, ls=(0, (4, 3)), zorder=4, label="race line")
    if len(xy):
        mark_start(ax, raceline.xy if raceline is not None else xy, xy[0])
    off = ~np.asarray(trace["on_track"], bool)
    if off.any():
        ax.plot(xy[off, 0], xy[off, 1], "x", color="tab:red", ms=3, zorder=5, label="off track")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=7)
    return lc


def friction_change_time(trace) -> float | None:
    """The first time [s] the true friction differs from its initial value (``None``: never)."""
    mu = np.asarray(trace["mu_true"], float)
    hit = np.flatnonzero(mu != mu[0]) if len(mu) else []
    return float(np.asarray(trace["t"], float)[hit[0]]) if len(hit) else None


def lap_ends(trace) -> np.ndarray:
    """The times [s] at which a lap is completed (the trace's ``lap`` column increases)."""
    lap = np.asarray(trace["lap"], float)
    return np.asarray(trace["t"], float)[1:][np.diff(lap) > 0]


def _mark_laps(ax, trace) -> None:
    for n, t in enumerate(lap_ends(trace), start=1):
        ax.axvline(t, color="0.45", ls=":", lw=1.0, label="lap completed" if n == 1 else "_nolegend_")
        ax.text(t, 0.98, f" lap {n}", transform=ax.get_xaxis_transform(), va="top", fontsize=7, color="0.35")


def _time_figure(plt, t, title, ylabel, series):
    """One figure of several time series ``[(values, plot kwargs), ...]`` against ``t``."""
    fig, ax = plt.subplots(figsize=(7, 3.2))
    for values, kw in series:
        ax.plot(t, values, **kw)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    return fig, ax


def trajectory_figure(result):
    """``trajectory.png``: :func:`trajectory_plot` of the race with a speed colour bar."""
    plt = pyplot()
    s = result.summary
    fig, ax = plt.subplots(figsize=(7, 6))
    laps = ", ".join(f"{t:.2f}" for t in s["lap_times_s"]) or "none"
    lc = trajectory_plot(ax, result.track, result.raceline, result.trace,
                         f"{s['controller']} on {s['track']} ({s['scenario']}): laps [{laps}] s, "
                         f"off track {s['violation_time_s']:.2f} s")
    ax.title.set_fontsize(8)
    colorbar(fig, ax, lc, "speed [m/s]")
    return fig


def mu_figure(trace):
    """``mu.png``: true and estimated friction, the onset of the friction change and the lap ends."""
    fig, ax = _time_figure(pyplot(), trace["t"], "friction coefficient: truth and estimate", "mu [-]",
                           [(trace["mu_true"], dict(color="k", lw=1.5, label="true")),
                            (trace["mu_est"], dict(color="tab:orange", lw=1.2, label="estimate"))])
    t_on = friction_change_time(trace)
    if t_on is not None:
        ax.axvline(t_on, color="tab:red", ls="--", lw=1.0, label=f"friction change (t = {t_on:.2f} s)")
    _mark_laps(ax, trace)
    ax.legend(fontsize=7)
    return fig


def speed_figure(trace):
    """``speed.png``: the car's speed against the planner's reference speed, with the lap ends."""
    fig, ax = _time_figure(pyplot(), trace["t"], "speed: driven and reference", "speed [m/s]",
                           [(np.hypot(trace["vx"], trace["vy"]), dict(lw=1.2, label="speed")),
                            (trace["v_ref"], dict(lw=1.0, ls="--", label="reference speed"))])
    _mark_laps(ax, trace)
    ax.legend(fontsize=7)
    return fig


def race_plots(result, out_dir) -> list[Path]:
    """Write :data:`PLOT_FILES` (trajectory, mu, speed) into ``out_dir``; return their paths."""
    plt = pyplot()
    out = Path(out_dir)
    builders = (lambda: trajectory_figure(result), lambda: mu_figure(result.trace),
                lambda: speed_figure(result.trace))
    paths = []
    for name, build in zip(PLOT_FILES, builders, strict=True):
        fig = build()
        try:
            fig.savefig(out / name, dpi=130, bbox_inches="tight")
        finally:
            plt.close(fig)
        paths.append(out / name)
    return paths
