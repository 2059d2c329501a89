"""``llampc race``: help texts and defaults from RaceSettings, the warning of a friction change that
cannot start, the printed result folder."""

import dataclasses
import json
import re

import numpy as np
import pytest

from llampc.cli.main import main
from llampc.cli.race import friction_never_changes
from llampc.experiments.outputs import read_csv
from llampc.experiments.runner import RaceSettings
from llampc.simulation import FrictionSchedule, scenario_from_name

FIELDS = {f.name: f for f in dataclasses.fields(RaceSettings)}
FAST = ["race", "--track", "oval", "--controller", "oracle", "--bank-size", "500", "--no-plots"]


def option_helps(text: str) -> dict[str, str]:
    """``{--option: its help text}`` of an unwrapped argparse help text (``COLUMNS`` set wide)."""
    out, current = {}, None
    for line in text.splitlines():
        m = re.match(r"^  (-\S.*?)(?:\s{2,}(.*))?$", line)   # invocation, then the help after 2+ spaces
        if m:
            current = m.group(1).split(", ")[-1].split()[0]
            out[current] = (m.group(2) or "").strip()
        elif current and line.startswith("    ") and line.strip():
            out[current] = (out[current] + " " + line.strip()).strip()
        else:
            current = None
    return out


def default_matches(shown: str, default) -> bool:
    if default is None:
        return shown == "none"
    if isinstance(default, str):
        return shown == (default or "''")
    return float(shown) == default


def test_every_race_option_has_help_and_the_settings_default(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "1000")
    assert main(["race", "--help"]) == 0
    helps = option_helps(capsys.readouterr().out)
    assert len(helps) >= 19
    settings_options = 0
    for option, text in helps.items():
        assert text, f"{option} has no help text"
        name = option[2:].replace("-", "_")
        if name in FIELDS:
            settings_options += 1
            f = FIELDS[name]
            assert " ".join(f.metadata["doc"].split()) in text, option
            m = re.search(r"\[default: ([^\]]*)\]$", text)
            assert m, f"{option} shows no default: {text!r}"
            assert default_matches(m.group(1), f.default), (option, m.group(1), f.default)
        elif option in ("--config", "--out"):
            assert "[default: " in text, option
    assert settings_options == 16      # track ... mpc_solver, plant: every option that sets a RaceSettings field


def test_one_lap_with_a_lap_onset_warns_and_the_friction_indeed_stays(capsys, tmp_path):
    out = tmp_path / "run"
    assert main([*FAST, "--laps", "1", "--out", str(out)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    warnings = [line for line in err if line.startswith("llampc: warning:")]
    assert len(warnings) == 1
    assert "lap>=1" in warnings[0] and "never changes" in warnings[0] and "--laps 2" in warnings[0]
    mu = read_csv(out / "trace.csv")["mu_true"]
    assert len(mu) > 100 and np.all(mu == mu[0])


def test_two_laps_do_not_warn_and_the_friction_changes(capsys, tmp_path):
    out = tmp_path / "run"
    assert main([*FAST, "--laps", "2", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "warning" not in captured.err
    assert captured.out.strip().splitlines()[-1] == f"results in {out}/"
    mu = read_csv(out / "trace.csv")["mu_true"]
    assert mu[-1] < 0.7 * mu[0]
    assert json.loads((out / "summary.json").read_text())["laps_completed"] == 2


@pytest.mark.parametrize("onset,settings,warns", [
    ("lap>=1", dict(laps=1), True),
    ("lap>=2", dict(laps=2), True),
    ("lap>=2", dict(laps=3), False),
    ("t>=5", dict(laps=1, max_time=5.0), True),
    ("t>=5", dict(laps=1, max_time=6.0), False),
    ("t>=25", dict(laps=1), True),                           # the time limit is 20 s per lap
    ("s>=10", dict(laps=1), True),                           # one lap of the 10 m track below
    ("s>=9.5", dict(laps=1), False),
])
def test_friction_never_changes(onset, settings, warns):
    s = RaceSettings(controller="oracle", **settings)
    msg = friction_never_changes(s, FrictionSchedule(kind="gradual", onset=onset), track_length=10.0)
    assert (msg is not None) == warns
    if warns:
        assert onset in msg and "\n" not in msg


def test_constant_friction_never_warns():
    s = RaceSettings(laps=1)
    assert friction_never_changes(s, scenario_from_name("constant"), 10.0) is None
    assert friction_never_changes(s, scenario_from_name("sudden"), 10.0) is not None
