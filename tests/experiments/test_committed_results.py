"""The committed reproduction (docs/results) is reproducible: a fresh rerun of a cell gives its numbers."""

import dataclasses
import json
from pathlib import Path

import pytest

from llampc.experiments.runner import RaceSettings, run_race

RESULTS = Path(__file__).resolve().parents[2] / "docs" / "results" / "runs"


def _committed(pattern: str) -> dict:
    hits = sorted(RESULTS.glob(pattern))
    if not hits:
        pytest.fail(f"no committed run matches docs/results/runs/{pattern}")
    return json.loads((hits[0] / "summary.json").read_text())


@pytest.mark.parametrize("pattern", ["ethzmobil-paper-exp2-oracle-s0-*", "ethzmobil-paper-exp2-lla20k-N20000-W10-s0-*"])
def test_rerun_of_a_committed_cell_gives_its_numbers(pattern, shared):
    committed = _committed(pattern)
    fields = {f.name for f in dataclasses.fields(RaceSettings)}
    settings = RaceSettings(**{k: v for k, v in committed["settings"].items() if k in fields and k != "track"})
    settings = dataclasses.replace(settings, track=str(shared("tracks", "ethzmobil.csv")))
    fresh = run_race(settings).summary
    assert fresh["laps_completed"] == committed["laps_completed"]
    assert fresh["lap_times_s"] == pytest.approx(committed["lap_times_s"], rel=1e-9)
    for key in ("violation_time_s", "mean_deviation_m", "mu_abs_error_mean", "mpc_cost_mean"):
        assert fresh[key] == pytest.approx(committed[key], rel=1e-9, abs=1e-12), key
