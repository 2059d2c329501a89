"""The plots of a run folder, checked through their matplotlib objects (titles, labels, artists) on a
synthetic race along the oval's centre line: friction drops at t = 2 s, lap 1 ends at step 150."""

from types import SimpleNamespace

import numpy as np
import pytest
from matplotlib.collections import LineCollection

from llampc.experiments.plots import (
    PLOT_FILES,
    friction_change_time,
    lap_ends,
    mu_figure,
    pyplot,
    race_plots,
    speed_figure,
    trajectory_figure,
)
from llampc.experiments.runner import RaceResult

N, LAP_STEP, DROP_T = 200, 150, 2.0


@pytest.fixture(scope="module")
def race():
    from llampc.tracks import load_track

    track = load_track("oval")
    raceline = SimpleNamespace(xy=track.centre)              # the plots need the race line's points only
    t = 0.02 * np.arange(1, N + 1)
    idx = np.arange(N) * (len(raceline.xy) // LAP_STEP) % len(raceline.xy)
    xy = raceline.xy[idx]
    on = np.ones(N, bool)
    on[60:65] = False
    trace = {"t": t, "x": xy[:, 0], "y": xy[:, 1], "vx": np.full(N, 2.0), "vy": np.zeros(N),
             "mu_true": np.where(t >= DROP_T, 0.6, 0.909), "mu_est": np.full(N, 0.8),
             "lap": (np.arange(N) >= LAP_STEP).astype(float), "on_track": on, "v_ref": np.full(N, 2.5)}
    summary = {"controller": "lla", "track": "oval", "scenario": "sudden", "lap_times_s": [3.0],
               "violation_time_s": 0.1}
    return RaceResult(summary, trace, track, raceline)


def vlines(ax):
    """``{label: x}`` of the vertical lines of ``ax``."""
    return {ln.get_label(): ln.get_xdata()[0] for ln in ax.get_lines()
            if len(set(np.atleast_1d(ln.get_xdata()))) == 1 and len(ln.get_xdata()) == 2}


def test_speed_plot_has_a_title_and_a_quantity_with_unit(race):
    fig = speed_figure(race.trace)
    ax = fig.axes[0]
    assert ax.get_title() and ax.get_ylabel() == "speed [m/s]" and ax.get_xlabel() == "t [s]"
    assert vlines(ax)["lap completed"] == pytest.approx(race.trace["t"][LAP_STEP])
    pyplot().close(fig)


def test_mu_plot_marks_the_friction_change_and_the_laps(race):
    assert friction_change_time(race.trace) == pytest.approx(DROP_T)
    assert lap_ends(race.trace) == pytest.approx([race.trace["t"][LAP_STEP]])
    fig = mu_figure(race.trace)
    ax = fig.axes[0]
    lines = vlines(ax)
    change = [x for label, x in lines.items() if label.startswith("friction change")]
    assert change == [pytest.approx(DROP_T)]
    assert lines["lap completed"] == pytest.approx(race.trace["t"][LAP_STEP])
    assert any(t.get_text().strip() == "lap 1" for t in ax.texts)
    assert ax.get_title() and "mu" in ax.get_ylabel()
    pyplot().close(fig)


def test_constant_friction_has_no_change_marker(race):
    trace = dict(race.trace, mu_true=np.full(N, 0.909), lap=np.zeros(N))
    assert friction_change_time(trace) is None and len(lap_ends(trace)) == 0
    fig = mu_figure(trace)
    assert vlines(fig.axes[0]) == {}
    pyplot().close(fig)


def test_trajectory_draws_the_race_line_on_top_with_start_and_direction(race):
    fig = trajectory_figure(race)
    ax = fig.axes[0]
    path = [c for c in ax.collections if isinstance(c, LineCollection)]
    line = [ln for ln in ax.get_lines() if ln.get_label() == "race line"]
    assert len(path) == 1 and len(line) == 1
    assert line[0].get_zorder() > path[0].get_zorder() and line[0].get_linestyle() != "-"
    start = [ln for ln in ax.get_lines() if ln.get_label() == "start"]
    x0 = np.array([race.trace["x"][0], race.trace["y"][0]])
    assert len(start) == 1 and np.allclose(start[0].get_xydata()[0], x0)
    arrows = [t for t in ax.texts if getattr(t, "arrow_patch", None) is not None]
    assert len(arrows) == 1
    direction = np.subtract(arrows[0].xy, arrows[0].xyann)
    motion = np.array([race.trace["x"][5], race.trace["y"][5]]) - x0
    assert np.dot(direction, motion) > 0                     # it points the way the car drives
    assert any(ln.get_label() == "off track" for ln in ax.get_lines())
    assert (ax.get_xlabel(), ax.get_ylabel(), ax.get_aspect()) == ("x [m]", "y [m]", 1.0)
    pyplot().close(fig)


def test_race_plots_writes_the_plot_files(race, tmp_path):
    paths = race_plots(race, tmp_path)
    assert [p.name for p in paths] == list(PLOT_FILES)
    for p in paths:
        assert p.read_bytes()[:4] == b"\x89PNG"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(PLOT_FILES)
