import json

import numpy as np
import pytest

from llampc.experiments.metrics import (
    lap_crossing_times,
    lap_times,
    step_time_stats,
    summarize,
)
from llampc.experiments.outputs import (
    atomic_write_text,
    read_csv,
    write_csv,
    write_json,
)


def test_lap_crossings_interpolated_within_step():
    # constant speed 2 m/s on a 10 m loop: crossings at exactly 5, 10, 15 s though steps are 0.3 s
    dt = 0.3
    t = np.arange(1, 60) * dt
    s = 2.0 * t
    c = lap_crossing_times(t, s, 10.0, dt=dt)
    np.testing.assert_allclose(c, [5.0, 10.0, 15.0], atol=1e-12)
    assert lap_times(c[:3]) == pytest.approx([5.0, 5.0, 5.0])


def test_lap_crossings_ignore_backward_jitter():
    t = np.arange(1, 8) * 1.0
    s = np.array([3.0, 6.0, 9.9, 10.1, 9.95, 10.2, 13.0])  # crosses once, wobbles around the line
    assert len(lap_crossing_times(t, s, 10.0, dt=1.0)) == 1


def test_step_time_stats():
    st = step_time_stats(np.array([1e-3, 2e-3, 3e-3]))
    assert st["median"] == pytest.approx(2.0) and st["max"] == pytest.approx(3.0)


def test_summarize_counts_violation_and_deviation():
    n, dt = 100, 0.02
    trace = {"t": np.arange(1, n + 1) * dt, "s": np.linspace(0.05, 5.0, n), "on_track": np.r_[np.ones(90), np.zeros(10)],
             "mu_est": np.full(n, 0.8), "mu_true": np.full(n, 0.9), "mpc_cost": np.ones(n),
             "deviation": np.full(n, -0.02), "step_time_ms": np.full(n, 1.5), "mpc_success": np.ones(n, bool)}
    s = summarize(trace, 10.0, dt, 3)
    assert s["violation_time_s"] == pytest.approx(0.2)
    assert s["mean_deviation_m"] == pytest.approx(0.02)
    assert s["mu_abs_error_mean"] == pytest.approx(0.1)
    assert s["laps_completed"] == 0 and s["solver_failures"] == 0


def test_atomic_outputs_roundtrip(tmp_path):
    write_json(tmp_path / "a.json", {"x": float("nan"), "y": np.float64(2.5), "z": np.arange(3)})
    assert json.loads((tmp_path / "a.json").read_text()) == {"x": None, "y": 2.5, "z": [0, 1, 2]}
    write_csv(tmp_path / "t.csv", {"t": np.array([0.1, 0.2]), "ok": np.array([True, False]), "f": np.array(["none", "brake"])})
    back = read_csv(tmp_path / "t.csv")
    np.testing.assert_allclose(back["t"], [0.1, 0.2])
    np.testing.assert_allclose(back["ok"], [1, 0])
    assert list(back["f"]) == ["none", "brake"]
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    import os
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o666 & ~mask  # not mkstemp's 0600


def test_atomic_write_leaves_old_file_on_failure(tmp_path, monkeypatch):
    p = tmp_path / "s.json"
    atomic_write_text(p, "old")
    import os

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        atomic_write_text(p, "new")
    assert p.read_text() == "old"
    assert not [q for q in tmp_path.iterdir() if q.name.endswith(".tmp")]


def test_mu_error_after_change_counts_from_settle_time_after_first_move():
    from llampc.experiments.metrics import mu_error_after_change

    t = np.arange(10.0)
    mu_true = np.array([1.0] * 3 + [0.8] * 7)  # moves at t = 3
    mu_est = np.array([0.5] * 5 + [0.9] * 5)  # 0.1 off from t = 5 on
    assert mu_error_after_change({"t": t, "mu_true": mu_true, "mu_est": mu_est}, settle_s=2.0) == pytest.approx(0.1)
    assert mu_error_after_change({"t": t, "mu_true": np.ones(10), "mu_est": mu_est}) is None


def test_change_end_is_the_end_of_a_sudden_drop_and_the_onset_of_a_gradual_one():
    from llampc.experiments.metrics import change_end

    t = np.arange(200) * 0.02
    sudden = np.where(t < 1.0, 1.0, 0.6)  # one step
    assert change_end(t, sudden) == pytest.approx(1.0)
    gradual = np.clip(1.0 - 0.1 * np.maximum(t - 0.5, 0.0), 0.6, None)  # falls from 0.5 s for 2 s+
    assert change_end(t, gradual) == pytest.approx(0.5)  # where the ramp starts
    assert change_end(t, np.ones(200)) is None
