import json

import pytest

from llampc.cli.main import main


@pytest.fixture
def cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("LLAMPC_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "track-cli-cache"))


def test_track_list(capsys):
    assert main(["track", "list"]) == 0
    out = capsys.readouterr().out.split()
    assert "switchback" in out and len(out) >= 2


def test_track_show_json(cache, capsys, ethzmobil_csv):
    assert main(["track", "show", str(ethzmobil_csv), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    for key in ("length_m", "min_width_m", "raceline_length_m", "raceline_min_margin_m",
                "raceline_curvature_cost", "centerline_curvature_cost", "planned_lap_time_s"):
        assert key in data
    assert data["length_m"] == pytest.approx(12.85, abs=0.05)
    assert data["min_width_m"] == pytest.approx(0.46, abs=0.01)
    assert data["raceline_min_margin_m"] >= 0.04
    assert data["raceline_curvature_cost"] < data["centerline_curvature_cost"]
    laps = data["planned_lap_time_s"]
    assert set(laps) == {"0.5", "0.7", "0.909", "1"}
    assert laps["0.5"] > laps["0.7"] > laps["0.909"] > laps["1"] > 5.32


def test_track_plot_writes_png(cache, tmp_path, capsys, ethzmobil_csv):
    out = tmp_path / "t.png"
    assert main(["track", "plot", str(ethzmobil_csv), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_unknown_track_is_a_one_line_error(capsys):
    assert main(["track", "show", "no-such-track"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("llampc: error:") and "\n" not in err
