"""Smoke test of ``llampc bench`` (tiny configuration; the real figures live in benchmarks/)."""

import json

import numpy as np
import pytest

from llampc.cli.main import main
from llampc.errors import LlampcInputError
from llampc.experiments.bench import PHASES, parse_config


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
