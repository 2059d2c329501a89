"""Plant on the paper's tracks (read from ../shared, via llampc.tracks)."""

import numpy as np
import pytest

from llampc.simulation import Simulator, scenario_from_name, start_state
from llampc.vehicle import ORCA

tracks_io = pytest.importorskip("llampc.tracks.io")


@pytest.mark.parametrize("fixture, heading", [("ethz_csv", -np.pi / 4), ("ethzmobil_csv", 0.0)])
def test_start_state_matches_research_code(request, fixture, heading):
    track = tracks_io.load_track(request.getfixturevalue(fixture))
    x0 = start_state(track)
    np.testing.assert_allclose(x0[:2], track.centre[0], atol=1e-12)
    # the spline heading of the track differs from the research code's constant by < 1 degree
    assert abs(x0[2] - heading) < np.deg2rad(1.0)
    np.testing.assert_array_equal(x0[3:], [0.1, 0.0, 0.0])


def pursuit(track, x, s, lookahead=0.25, v_ref=1.2):
    """Pure pursuit of the centre line with a proportional speed loop (test driver only)."""
    target, _, _, _ = track.interpolate(np.float64(s + lookahead))
    dx, dy = target - x[:2]
    alpha = np.arctan2(dy, dx) - x[2]
    delta = np.arctan2(2 * ORCA.wheelbase * np.sin(alpha), np.hypot(dx, dy))
    return np.array([0.15 + 0.5 * (v_ref - x[3]), delta])


def test_one_lap_on_ethz_with_lap_event_onset(ethz_csv):
    track = tracks_io.load_track(ethz_csv)
    sim = Simulator(track=track, schedule=scenario_from_name("sudden"))
    x = sim.reset(start_state(track))
    res = []
    for _ in range(2000):
        r = sim.step(pursuit(track, x, sim.s % track.length))
        x = r.x
        res.append(r)
        if r.s > track.length + 0.3:  # a bit past the line: the drop (0.2 s) is complete
            break
    laps = np.array([r.lap for r in res])
    assert laps[-1] == 1 and all(r.on_track for r in res)
    i1 = int(np.argmax(laps >= 1))
    assert res[i1 - 1].s < track.length <= res[i1].s
    mus = np.array([r.mu_true for r in res])
    np.testing.assert_allclose(mus[: i1 + 2], ORCA.mu)
    np.testing.assert_allclose(mus[i1 + 11:], ORCA.mu * (21 / 22) ** 10, rtol=1e-9)


@pytest.mark.parametrize("fixture", ["ethz_csv", "ethzmobil_csv"])
def test_on_track_flag_matches_track_body_inside(request, fixture):
    """The plant's flag is the whole body's test, which leaves the track before the centre's disc."""
    from llampc.vehicle import ORCA_HALF_LENGTH, ORCA_HALF_WIDTH

    track = tracks_io.load_track(request.getfixturevalue(fixture))
    sim = Simulator(track=track)
    x = start_state(track, 1.0)
    x[2] += 0.4  # aim at the left border: the car leaves the track
    sim.reset(x)
    flags, truth, disc = [], [], []
    for _ in range(60):
        r = sim.step([0.3, 0.0])
        flags.append(r.on_track)
        truth.append(bool(track.body_inside(r.x[:2], r.x[2], ORCA_HALF_WIDTH, ORCA_HALF_LENGTH)))
        disc.append(bool(track.is_inside(r.x[:2], half_width=ORCA_HALF_WIDTH)))
    assert flags == truth and flags[0] and not flags[-1]
    assert flags.index(False) < disc.index(False)


def test_env_on_ethz_with_paper_preset(ethz_csv):
    from llampc.simulation import RacingEnv

    env = RacingEnv(track=tracks_io.load_track(ethz_csv), scenario="paper-exp3", laps=1, max_time=4.0)
    assert env.schedule.onset == "t>=3.3"  # the track's name selects the ETHZ onset
    obs, info = env.reset(seed=0)
    mus = []
    for _ in range(200):
        obs, r, term, trunc, info = env.step(pursuit(env.track, obs, info["s"] % env.track.length))
        mus.append(info["mu_true"])
        if term or trunc:
            break
    assert trunc and info["t"] == pytest.approx(4.0)
    assert mus[int(3.3 / 0.02) - 1] == pytest.approx(ORCA.mu)
    assert mus[-1] == pytest.approx(ORCA.mu * (21 / 22) ** 10)


def test_progress_matches_tracks_progress_tracker(ethzmobil_csv):
    from llampc.tracks import ProgressTracker

    track = tracks_io.load_track(ethzmobil_csv)
    x0 = start_state(track, 0.5)
    xy, heading, _, _ = track.interpolate(np.float64(track.length - 0.4))  # on the grid behind the line
    x0[:3] = [xy[0], xy[1], heading]
    sim = Simulator(track=track)
    sim.reset(x0)
    tracker = ProgressTracker(track)
    s0, _ = tracker.update(x0[:2])
    assert sim.s == pytest.approx(s0) and s0 == pytest.approx(-0.4, abs=1e-6)
    x = x0
    for _k in range(1100):
        r = sim.step(pursuit(track, x, sim.s % track.length, v_ref=1.5))
        x = r.x
        s_ref, lap_ref = tracker.update(x[:2])
        assert r.s == pytest.approx(s_ref, abs=1e-9) and r.lap == lap_ref
    assert r.lap == 1
