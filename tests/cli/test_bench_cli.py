"""Smoke test of ``llampc bench`` (tiny configuration; the real figures live in benchmarks/)."""

import json

import numpy as np
import pytest

from llampc.cli.main import main
from llampc.errors import LlampcInputError
from llampc.experiments.bench import PHASES, format_table, parse_config


def test_parse_config():
    c = parse_config("lla-2e4")
    assert (c.controller, c.bank_size) == ("lla", 20000)
    assert parse_config("lla-100").bank_size == 100
    assert parse_config("apacrace").controller == "apacrace"
    for bad in ("lla-0", "lla-1.5", "lla-x", "mpc", "lla-1e9", "oracle/solver"):
        with pytest.raises(LlampcInputError):
            parse_config(bad)


def test_bench_quick_json(capsys):
    rc = main(["bench", "--quick", "--json", "--track", "switchback", "--configs", "lla-100", "oracle"])
    assert rc == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["steps"] == 20 and rep["scenario"] == "paper-exp2" and rep["mpc"]["solver"] == "rti"
    res = {r["name"]: r for r in rep["results"]}
    assert set(res) == {"lla-100", "oracle"}
    lla, orc = res["lla-100"], res["oracle"]
    assert lla["bank_size"] == 100 and orc["bank_size"] is None
    for r in (lla, orc):
        assert r["steps"] == 20 and r["ended"] == "ok" and r["mpc_failures"] == 0
        st = r["step_ms"]
        assert 0 < st["median"] <= st["p99"] <= st["max"]
        assert set(r["phases_ms"]) == set(PHASES)
        # the phases are parts of the step: their means add up to at most the mean step time
        assert sum(r["phases_ms"][k]["mean"] for k in PHASES) <= st["mean"] * 1.001
        assert r["phases_ms"]["mpc"]["median"] > 0 and r["setup_s"] > 0
        assert "peak_rss_mb" not in r                      # --quick skips the memory subprocesses
    assert lla["phases_ms"]["bank"]["median"] > 0 and orc["phases_ms"]["bank"]["max"] == 0
    assert orc["ratio_to_oracle"] == 1.0
    assert np.isfinite(lla["ratio_to_oracle"])


def test_bench_table_and_mpc_option(capsys):
    legacy = "nominal/hpipm_warm_start=false,jit=false"
    rc = main(["bench", "--quick", "--track", "switchback", "--configs", "nominal", legacy, "--steps", "3",
               "--warmup", "1", "--mpc", "hpipm_mode=speed_abs"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "3 timed steps" in out and "median" in out
    assert sum(line.startswith("nominal ") for line in out.splitlines()) == 1 and legacy in out
    c = parse_config(legacy)
    assert c.name == legacy and c.mpc == (("hpipm_warm_start", False), ("jit", False))


def test_bench_bad_input_is_one_line(capsys):
    assert main(["bench", "--quick", "--configs", "lla-abc"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lla-abc" in err[0]
    assert main(["bench", "--quick", "--configs", "nominal", "--mpc", "solverr=sqp"]) == 2
    assert "solverr" in capsys.readouterr().err


# -- the high-fidelity configurations (the full-size car on the multibody plant) --------------------
def test_parse_hifi_configs():
    c = parse_config("hifi-lla-1e4")
    assert (c.controller, c.bank_size, c.plant) == ("lla", 10000, "commonroad-mb")
    assert parse_config("hifi-oracle/hpipm_tol=1e-6").mpc == (("hpipm_tol", 1e-6),)
    assert parse_config("oracle").plant == "orca"
    for bad in ("hifi-apacrace", "hifi-lla-x", "hifi-"):
        with pytest.raises(LlampcInputError):
            parse_config(bad)


def _circuit(path):
    """A 237 m full-size oval (two 40 m straights, two half circles of radius 25 m), TUM's columns."""
    n, m, r = 20, int(np.pi * 25.0 / 2.0), 25.0
    a = np.pi * np.arange(m) / m
    xs = np.r_[-20 + 2.0 * np.arange(n), 20 + r * np.sin(a), 20 - 2.0 * np.arange(n), -20 - r * np.sin(a)]
    ys = np.r_[np.full(n, -r), -r * np.cos(a), np.full(n, r), r * np.cos(a)]
    np.savetxt(path, np.c_[xs, ys, np.full(xs.size, 6.0), np.full(xs.size, 6.0)], fmt="%.4f", delimiter=",",
               header="x_m,y_m,w_tr_right_m,w_tr_left_m")
    return str(path)


def test_bench_hifi_configs_report_the_work_against_the_period(tmp_path, capsys):
    pytest.importorskip("vehiclemodels")
    track = _circuit(tmp_path / "oval.csv")
    args = ["bench", "--configs", "hifi-oracle", "hifi-nominal", "--steps", "5", "--warmup", "2", "--no-memory",
            "--track", track]
    assert main(args + ["--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["plant"] == "commonroad-mb" and rep["scenario"] == "linear-decay" and rep["period_ms"] == 20.0
    assert [r["name"] for r in rep["results"]] == ["hifi-oracle", "hifi-nominal"]
    for r in rep["results"]:
        assert r["steps"] == 5 and r["ended"] == "ok" and 0 < r["total_ms"]["median"] <= r["total_ms"]["max"]
    assert rep["results"][0]["ratio_to_oracle"] == 1.0
    table = format_table(rep)
    assert "against the 20 ms control period" in table and "  hifi-nominal: median " in table


def test_bench_does_not_mix_orca_and_hifi_configs(capsys):
    assert main(["bench", "--configs", "oracle", "hifi-oracle", "--no-memory"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot be measured in one run" in err[0]
