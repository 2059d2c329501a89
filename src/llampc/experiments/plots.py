"""Plots of one race (matplotlib, Agg backend; no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def draw_track(ax, track, raceline=None):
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


def trajectory_plot(ax, track, raceline, trace, title=""):
    from matplotlib.collections import LineCollection

    draw_track(ax, track, raceline)
    xy = np.column_stack([trace["x"], trace["y"]])
    v = np.hypot(trace["vx"], trace["vy"])
    seg = np.stack([xy[:-1], xy[1:]], axis=1)
    lc = LineCollection(seg, cmap="viridis", linewidths=1.6)
    lc.set_array(0.5 * (v[:-1] + v[1:]))
    ax.add_collection(lc)
    off = ~np.asarray(trace["on_track"], bool)
    if off.any():
        ax.plot(xy[off, 0], xy[off, 1], "x", color="tab:red", ms=3, label="off track")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=7)
    return lc


def _time_plot(plt, path, t, ylabel, series) -> Path:
    """One figure of several time series ``[(values, plot kwargs), ...]`` against ``t``, saved to ``path``."""
    fig, ax = plt.subplots(figsize=(7, 3.2))
    for values, kw in series:
        ax.plot(t, values, **kw)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(ylabel)
    ax.legend()
    ax.grid(alpha=0.3)
    fig.savefig(path, dpi=130, bbox_inches="tight")
    plt.close(fig)
    return path


def race_plots(result, out_dir) -> list[Path]:
    """Write trajectory.png, mu.png and speed.png into ``out_dir``; return their paths."""
    plt = _plt()
    out = Path(out_dir)
    tr, s = result.trace, result.summary
    paths = []
    fig, ax = plt.subplots(figsize=(7, 6))
    laps = ", ".join(f"{t:.2f}" for t in s["lap_times_s"]) or "none"
    lc = trajectory_plot(ax, result.track, result.raceline, tr,
                         f"{s['controller']} on {s['track']} ({s['scenario']}): laps [{laps}] s, "
                         f"off track {s['violation_time_s']:.2f} s")
    ax.title.set_fontsize(8)
    fig.colorbar(lc, ax=ax, label="speed [m/s]")
    paths.append(out / "trajectory.png")
    fig.savefig(paths[-1], dpi=130, bbox_inches="tight")
    plt.close(fig)

    paths.append(_time_plot(plt, out / "mu.png", tr["t"], "friction coefficient mu",
                            [(tr["mu_true"], dict(color="k", lw=1.5, label="true")),
                             (tr["mu_est"], dict(color="tab:orange", lw=1.2, label="estimate"))]))
    paths.append(_time_plot(plt, out / "speed.png", tr["t"], "[m/s]",
                            [(np.hypot(tr["vx"], tr["vy"]), dict(lw=1.2, label="speed")),
                             (tr["v_ref"], dict(lw=1.0, ls="--", label="reference speed"))]))
    return paths
