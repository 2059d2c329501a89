import numpy as np
import pytest

import llampc.planning.cache as cache
from llampc.planning import (
    PlanningSettings,
    RaceLineSettings,
    SpeedProfileSettings,
    plan_arrays,
)


def small_track():
    th = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    centre = np.c_[1.2 * np.cos(th), 0.8 * np.sin(th)]
    return centre, np.full(120, 0.2), np.full(120, 0.2)


FAST = PlanningSettings(raceline=RaceLineSettings(step=0.1, homotopy=()),
                        speed=SpeedProfileSettings(mu_min=0.5, mu_max=0.9, mu_step=0.4, n_speed=30, n_omega=30))


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("LLAMPC_CACHE_DIR", str(tmp_path))
    return tmp_path / "planning"


def _forbid_planning(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("planned again instead of reading the cache")
    monkeypatch.setattr(cache, "min_curvature_line", boom)


def test_cache_hit_returns_identical_arrays(cache_dir, monkeypatch):
    rl, lib = plan_arrays(*small_track(), settings=FAST)
    files = list(cache_dir.glob("*.npz"))
    assert len(files) == 1 and not list(cache_dir.glob("*.tmp"))
    _forbid_planning(monkeypatch)
    rl2, lib2 = plan_arrays(*small_track(), settings=FAST)
    for k in ("xy", "s", "psi", "kappa", "offset"):
        np.testing.assert_array_equal(getattr(rl2, k), getattr(rl, k))
    assert rl2.length == rl.length
    np.testing.assert_array_equal(lib2.v, lib.v)
    np.testing.assert_array_equal(lib2.mus, lib.mus)
    assert lib2.lap_time(0.7) == lib.lap_time(0.7)


def test_any_input_change_misses(cache_dir):
    c, wl, wr = small_track()
    plan_arrays(c, wl, wr, settings=FAST)
    k0 = cache.cache_key(c, wl, wr, None, cache.ORCA, cache.ORCA_LIMITS, FAST)
    wl2 = wl.copy()
    wl2[3] += 1e-9
    assert cache.cache_key(c, wl2, wr, None, cache.ORCA, cache.ORCA_LIMITS, FAST) != k0
    assert cache.cache_key(c, wl, wr, None, cache.ORCA.scaled(Cm1=1.01), cache.ORCA_LIMITS, FAST) != k0
    other = PlanningSettings(raceline=FAST.raceline, speed=SpeedProfileSettings(mu_min=0.5, mu_max=0.9,
                             mu_step=0.4, n_speed=30, n_omega=30, safety_factor=0.9))
    assert cache.cache_key(c, wl, wr, None, cache.ORCA, cache.ORCA_LIMITS, other) != k0


@pytest.mark.parametrize("garbage", [b"", b"not a zip file", b"PK\x03\x04truncated"])
def test_corrupt_entry_is_rebuilt(cache_dir, garbage, monkeypatch):
    rl, lib = plan_arrays(*small_track(), settings=FAST)
    (path,) = cache_dir.glob("*.npz")
    path.write_bytes(garbage)
    rl2, lib2 = plan_arrays(*small_track(), settings=FAST)
    np.testing.assert_array_equal(lib2.v, lib.v)
    np.testing.assert_array_equal(rl2.xy, rl.xy)
    assert path.stat().st_size > 1000                          # rewritten, readable again
    _forbid_planning(monkeypatch)
    rl3, lib3 = plan_arrays(*small_track(), settings=FAST)
    np.testing.assert_array_equal(lib3.v, lib.v)


def test_unwritable_cache_does_not_fail(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    monkeypatch.setenv("LLAMPC_CACHE_DIR", str(blocker))       # a file, not a folder
    rl, lib = plan_arrays(*small_track(), settings=FAST)
    assert lib.v.shape == (2, len(rl.s))


def test_planning_reports_progress_only_when_it_plans(tmp_path, monkeypatch, capsys):
    from llampc.planning import plan_track
    from llampc.tracks import load_track

    monkeypatch.setenv("LLAMPC_CACHE_DIR", str(tmp_path))
    track = load_track("oval")
    plan_track(track, progress=True)
    err = capsys.readouterr().err
    assert "planning race line" in err and "100%" in err
    plan_track(track, progress=True)  # from the cache: nothing to report
    assert capsys.readouterr().err == ""
