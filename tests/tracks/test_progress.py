import numpy as np
import pytest

from llampc.tracks import ProgressTracker, load_track


def drive(track, s_path, n_amp=0.08):
    """Points along the arc lengths ``s_path`` (unwrapped), weaving left and right."""
    n = n_amp * np.sin(2 * np.pi * s_path / 1.7)
    return track.interpolate(s_path)[0] + n[:, None] * track.normal(s_path)


@pytest.mark.parametrize("which", ["ethz", "switchback"])
def test_three_laps_with_a_start_line_crossing_and_a_reverse(which, request):
    track = load_track(request.getfixturevalue("ethz_csv") if which == "ethz" else which)
    L = track.length
    start = -0.3                                     # on the grid, just behind the start line
    fwd1 = np.arange(start, 0.2, 0.04)               # across the start line
    back = np.arange(0.2, 0.05, -0.02)               # a small reverse, just past the line
    fwd2 = np.arange(0.05, 3 * L + 0.5, 0.05)        # three laps and a bit
    back2 = np.arange(3 * L + 0.5, 3 * L - 0.1, -0.03)  # reversing back over the line
    s_path = np.concatenate([fwd1, back, fwd2, back2])
    pts = drive(track, s_path)
    tr = ProgressTracker(track)
    out = np.array([tr.update(p) for p in pts])
    np.testing.assert_allclose(out[:, 0], s_path, atol=1e-6)
    expected_lap = np.maximum(0, np.floor(s_path / L))
    np.testing.assert_array_equal(out[:, 1], expected_lap)
    i_end = len(fwd1) + len(back) + len(fwd2) - 1
    assert out[i_end, 1] == 3 and out[-1, 1] == 2
    assert tr.lap == 2 and tr.s == pytest.approx(s_path[-1] % L, abs=1e-6)
    tr.reset()
    assert tr.update(pts[len(fwd1) + len(back) + 10]) == (pytest.approx(fwd2[10], abs=1e-6), 0)
