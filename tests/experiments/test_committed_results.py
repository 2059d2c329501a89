"""The committed reproduction (docs/results) is reproducible: a fresh rerun of a cell gives its numbers.

Two levels, chosen by the :func:`~llampc.experiments.provenance.fingerprint` that
``docs/results/manifest.json`` records (Python, numpy/scipy/CasADi/OSQP versions, CPU ISA level,
the bank kernel's build):

* **same fingerprint**: the rerun is the same arithmetic, so every number agrees to 1e-9
  (bit-for-bit up to the decimal round trip of JSON);
* **another fingerprint** (another CPU, a patch release of a library): floating-point noise,
  amplified by the closed loop, moves the numbers. ``benchmarks/float_noise.py`` measures how much:
  24 reruns of each cell, each with one component of the first observed state moved by 1e-14 to
  1e-11. On ETHZMobil exp. 2 the largest changes were: lap 1 (the launch from rest, where tyre slip
  angles are ill-conditioned) 1.5 % (Oracle) and 2.0 % (LLA-MPC); the flying laps 2-3 together
  0.11 % and 0.23 %; mean deviation 18 % and 15 %; mu error 0 and 0.002; time off track 0. The
  tolerances below are about twice those; the mean MPC cost is not compared (one perturbed step
  can double it). A real change stays outside them: correcting the sudden-drop presets from 10 to
  9 multiplications moved laps 2-3 together by 1.2 %, five times their tolerance.
"""

import dataclasses
import json
from pathlib import Path

import pytest

from llampc.experiments.provenance import fingerprint
from llampc.experiments.runner import RaceSettings, run_race

RESULTS = Path(__file__).resolve().parents[2] / "docs" / "results"

CELLS = ("ethzmobil-paper-exp2-oracle-s0-*", "ethzmobil-paper-exp2-lla20k-N20000-W10-s0-*")
"""The committed cells rerun (one race of a few seconds each)."""

CROSS_PLATFORM = {
    "lap1_s": ("rel", 4e-2),
    "flying_laps_s": ("rel", 5e-3),
    "violation_time_s": ("abs", 0.04),
    "mean_deviation_m": ("rel", 0.4),
    "mu_abs_error_mean": ("abs", 0.005),
}
"""``quantity: (rel|abs, tolerance)`` on another fingerprint (see the module docstring)."""


def compared(summary: dict) -> dict:
    """The quantities of :data:`CROSS_PLATFORM` of a race summary."""
    laps = summary["lap_times_s"]
    return {"lap1_s": laps[0], "flying_laps_s": sum(laps[1:]),
            **{k: summary[k] for k in ("violation_time_s", "mean_deviation_m", "mu_abs_error_mean")}}


def _committed(pattern: str) -> dict:
    hits = sorted((RESULTS / "runs").glob(pattern))
    if not hits:
        pytest.fail(f"no committed run matches docs/results/runs/{pattern}")
    return json.loads((hits[0] / "summary.json").read_text())


def _committed_fingerprint() -> dict | None:
    return json.loads((RESULTS / "manifest.json").read_text()).get("fingerprint")


_RERUNS: dict = {}


def _rerun(pattern: str, shared, tables: dict | None = None) -> tuple[dict, dict]:
    """``(committed summary, fresh summary)`` of a cell (each race run once per session)."""
    key = (pattern, json.dumps(tables, sort_keys=True))
    if key not in _RERUNS:
        committed = _committed(pattern)
        fields = {f.name for f in dataclasses.fields(RaceSettings)}
        settings = RaceSettings(**{k: v for k, v in committed["settings"].items() if k in fields and k != "track"})
        settings = dataclasses.replace(settings, track=str(shared("tracks", "ethzmobil.csv")))
        _RERUNS[key] = (committed, run_race(settings, tables).summary)
    return _RERUNS[key]


@pytest.fixture
def reruns(shared):
    return lambda pattern, tables=None: _rerun(pattern, shared, tables)


@pytest.mark.parametrize("pattern", CELLS)
def test_rerun_of_a_committed_cell_gives_its_numbers(pattern, reruns):
    committed, fresh = reruns(pattern)
    assert fresh["laps_completed"] == committed["laps_completed"]
    got, want = compared(fresh), compared(committed)
    for key, (kind, tol) in CROSS_PLATFORM.items():  # holds on any machine
        if kind == "rel":
            assert got[key] == pytest.approx(want[key], rel=tol), key
        else:
            assert got[key] == pytest.approx(want[key], abs=tol), key
    if _committed_fingerprint() == fingerprint():  # the same arithmetic: the same numbers
        assert fresh["lap_times_s"] == pytest.approx(committed["lap_times_s"], rel=1e-9)
        for key in ("violation_time_s", "mean_deviation_m", "mu_abs_error_mean", "mpc_cost_mean"):
            assert fresh[key] == pytest.approx(committed[key], rel=1e-9, abs=1e-12), key


def test_manifest_records_the_fingerprint_of_the_committed_numbers():
    fp = _committed_fingerprint()
    assert fp is not None, "docs/results/manifest.json has no fingerprint: regenerate the reproduction"
    assert set(fp) == set(fingerprint()) and set(fp["packages"]) == set(fingerprint()["packages"])


def test_cross_platform_tolerances_separate_a_real_change(reruns):
    """A real change must fail the cross-platform check, or the tolerances are too wide: the same
    cells with the sudden drop one multiplication deeper (10 samples inside the window, x0.628,
    instead of the preset's 9, x0.658: the error the presets had until they were corrected)."""
    deeper = {"scenario": {"kind": "sudden", "onset": "t>=10.0", "duration": 0.21}}
    kind, tol = CROSS_PLATFORM["flying_laps_s"]
    for pattern in CELLS:
        _, fresh = reruns(pattern)
        _, changed = reruns(pattern, deeper)
        assert kind == "rel" and abs(compared(changed)["flying_laps_s"] / compared(fresh)["flying_laps_s"] - 1) > 2 * tol
