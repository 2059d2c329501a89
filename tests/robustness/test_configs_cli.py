"""Bad configs and command lines: exit code 2, one line ``llampc: error: ...`` naming the key, no
traceback; random configs are either accepted (a valid RaceSettings) or refused with ConfigError."""

import tomllib

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from llampc.errors import ConfigError, LlampcInputError
from llampc.experiments.runner import (
    RaceSettings,
    bank_memory_bytes,
    check_memory,
    load_config,
    validate_tables,
)
from llampc.settings import from_mapping

# (CLI arguments, phrase the message must contain)
BAD_OPTIONS = [
    (["--horizon", "0"], "horizon = 0"),
    (["--horizon", "-3"], "horizon = -3"),
    (["--bank-size", "0"], "bank_size = 0"),
    (["--bank-size", "-5"], "bank_size = -5"),
    (["--window", "0"], "window = 0"),
    (["--window", "5000", "--max-time", "1"], "window = 5000: must be <= the run length max_time / dt = 50 steps"),
    (["--window", "4000"], "run length max_time / dt = 3000 steps"),  # default: 3 laps x 20 s / 0.02 s
    (["--bank-size", "10000000", "--window", "100000", "--max-time", "2001"], "GiB"),   # beyond memory
    (["--laps", "0"], "laps = 0"),
    (["--max-time", "-1"], "max_time = -1.0"),
    (["--speed-scale", "0"], "speed_scale = 0.0"),
    (["--state-noise", "0", "0", "0", "0", "0", "-1"], "state_noise"),
    (["--state-noise", "nan", "0", "0", "0", "0", "0"], "state_noise"),
    (["--mu-top-k", "0"], "mu_top_k = 0"),
    (["--scenario", "nosuch"], "unknown scenario 'nosuch'"),
    (["--scenario", "suden"], "did you mean 'sudden'"),
    (["--laps", "three"], "--laps: invalid int value"),
    (["--controller", "mpc"], "--controller: invalid choice"),
    (["--state-noise", "1", "2"], "--state-noise"),
    (["--bogus"], "unrecognized arguments: --bogus"),
]


@pytest.mark.parametrize("args,phrase", BAD_OPTIONS, ids=[" ".join(a) for a, _ in BAD_OPTIONS])
def test_bad_command_line(cli_error, tmp_path, args, phrase):
    msg = cli_error("race", *args, "--out", tmp_path / "out")
    assert phrase in msg, msg
    assert not (tmp_path / "out").exists()


# (TOML text, phrase)
BAD_CONFIGS = [
    ('controler = "lla"\n', "unknown key 'controler' (did you mean 'controller'?)"),
    ('laps = "3"\n', "laps = '3': expected int, got str"),
    ('bank_size = 2.5\n', "bank_size = 2.5: expected int"),
    ('horizon = true\n', "horizon = True: expected int, got bool"),
    ('horizon = 0\n', "horizon = 0"),
    ('window = -1\n', "window = -1"),
    ('dt = 0.0\n', "dt = 0.0"),
    ('dt = nan\n', "must be finite"),
    ('max_time = inf\n', "must be finite"),
    ('laps = \n', "not valid TOML"),
    ('[mcp]\nq = 1.0\n', "unknown table [mcp] (did you mean 'mpc'?)"),
    ('[mpc]\nhorizn = 10\n', "unknown key 'horizn' (did you mean 'horizon'?)"),
    ('[mpc]\nTs = 0.0\n', "Ts = 0.0: must be > 0"),
    ('[mpc]\nTs = -0.02\n', "Ts = -0.02"),
    ('[mpc]\nTs = 0.05\n', "[mpc].Ts = 0.05 differs from the race's dt"),
    ('[mpc]\nhorizon = 10\n', "[mpc].horizon = 10 differs"),
    ('[mpc]\nsolver = "foo"\n', "solver = 'foo'"),
    ('[planner]\nspeed_scal = 1\n', "did you mean 'speed_scale'"),
    ('[planner]\nhalf_width = 5.0\n', "leaves no corridor"),
    ('[bank]\nDf = [1.3, 0.3]\n', "Df = (1.3, 0.3): must have lo <= hi"),
    ('[bank]\nDf = [0.3]\n', "Df = [0.3]: expected"),
    ('[bank]\nDff = [0.3, 1.3]\n', "unknown key 'Dff' (did you mean 'Df'?)"),
    ('[lookback]\nwindw = 3\n', "unknown key 'windw'"),
    ('[lookback]\nwindow = 3\n', "set the top-level 'window'"),
    ('[lookback]\nweights = [1, 2]\n', "weights"),
    ('[lookback]\nweights = "abc"\n', "weights = 'abc'"),
    ('[apacrace]\nfoo = 1\n', "unknown key 'foo'"),
    ('[scenario]\nkind = "sudden"\nfactor = 0.0\n', "factor = 0.0"),
    ('[scenario]\nkind = "sudden"\nfactor = -0.5\n', "factor = -0.5"),
    ('[scenario]\nkind = "sudn"\n', "did you mean 'sudden'"),
    ('[scenario]\npreset = "nosuch"\n', "unknown scenario 'nosuch'"),
    ('[scenario]\nkind = "gradual"\nonset = "tomorrow"\n', "onset = 'tomorrow'"),
    ('[scenario]\npatches = [{s_start = 1.0, s_end = 2.0, factor = -0.5}]\n', "factor = -0.5"),
    ('[scenario]\npatches = [1, 2]\n', "expected a table"),
]


@pytest.mark.parametrize("text,phrase", BAD_CONFIGS, ids=[t.replace("\n", " ") for t, _ in BAD_CONFIGS])
def test_bad_config_file(cli_error, tmp_path, text, phrase):
    cfg = tmp_path / "race.toml"
    cfg.write_text(text)
    msg = cli_error("race", "--config", cfg, "--out", tmp_path / "out")
    assert phrase in msg, msg
    assert not (tmp_path / "out").exists()


def test_config_file_missing_or_a_directory(cli_error, tmp_path):
    assert "config file not found" in cli_error("race", "--config", tmp_path / "none.toml")
    assert "is a directory" in cli_error("race", "--config", tmp_path)


def test_out_is_a_file(cli_error, tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    assert "exists and is not a folder" in cli_error("race", "--out", f)


@pytest.mark.parametrize("out,phrase", [
    ("/proc/llampc-no-such/run", "cannot write into /proc/llampc-no-such"),
    ("{tmp}/file/run", "file is a file, not a folder"),
    ("{tmp}/mine", "holds files that are not a run's outputs (notes.txt)"),
    (".", "is the current folder or holds it"),
])
def test_bad_out_is_refused_before_the_race(cli_error, tmp_path, monkeypatch, out, phrase):
    (tmp_path / "file").write_text("x")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    monkeypatch.chdir(tmp_path / "mine" if out == "." else tmp_path)

    def no_race(*a, **k):
        raise AssertionError("raced before checking --out")

    monkeypatch.setattr("llampc.experiments.runner.run_race", no_race)
    msg = cli_error("race", "--track", "oval", "--out", out.format(tmp=tmp_path))
    assert phrase in msg, msg
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


def test_memory_estimate_refuses_what_does_not_fit():
    s = RaceSettings(bank_size=1_000_000, window=10)
    need = bank_memory_bytes(1_000_000, 10)
    # at least the ring W x N float32 and theta N x 8 float64
    assert need >= 1_000_000 * (10 * 4 + 8 * 8)
    check_memory(s, available=10 * need)                      # fits
    with pytest.raises(ConfigError, match="GiB"):
        check_memory(s, available=need)                       # does not fit in 80 %
    check_memory(RaceSettings(controller="oracle", bank_size=1_000_000), available=1)  # no bank: no check


# ---- properties -------------------------------------------------------------------------------------
FIELDS = [f for f in RaceSettings.__dataclass_fields__]
values = st.one_of(st.none(), st.booleans(), st.integers(-10**9, 10**9), st.floats(allow_nan=True),
                   st.text(max_size=8), st.lists(st.floats(-1, 1), max_size=7),
                   st.sampled_from(["lla", "oracle", "nominal", "apacrace", "sudden", "rti", "numpy32", "oval"]))
keys = st.one_of(st.sampled_from(FIELDS), st.text(min_size=1, max_size=12))


@settings(max_examples=50, deadline=None)
@given(st.dictionaries(keys, values, max_size=5))
def test_random_top_level_configs_are_valid_or_config_errors(mapping):
    try:
        s = from_mapping(RaceSettings, mapping, where="random.toml")
    except ConfigError as e:
        assert "\n" not in str(e)
        return
    # accepted: every given key took its value, and the settings satisfy their own checks
    for k, v in mapping.items():
        assert getattr(s, k) == v or isinstance(v, int)       # ints are accepted for floats
    assert s.window <= s.run_steps or s.controller != "lla"
    assert 1 <= s.horizon <= 500 and s.bank_size >= 1 and s.dt > 0


table_names = st.one_of(st.sampled_from(["mpc", "planner", "bank", "lookback", "scenario", "apacrace"]),
                        st.text(min_size=1, max_size=8))
table_keys = st.sampled_from(["horizon", "Ts", "q", "solver", "speed_scale", "half_width", "Df", "Bf", "mode",
                              "weights", "threads", "kind", "factor", "onset", "patches", "collect_mu", "elm", "x"])
table_values = st.one_of(st.integers(-3, 30), st.floats(-1, 2), st.text(max_size=6), st.booleans(),
                         st.lists(st.floats(0, 2), max_size=7), st.sampled_from(["sudden", "t>=1", "relative"]))


@settings(max_examples=50, deadline=None)
@given(st.dictionaries(table_names, st.dictionaries(table_keys, table_values, max_size=3), max_size=3))
def test_random_tables_are_valid_or_config_errors(tables):
    try:
        validate_tables(tables)
    except LlampcInputError as e:
        assert "\n" not in str(e)


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.text(max_size=80))
@example("\r")  # a bare CR is no TOML newline: an error, not a file read as "\n"
def test_random_toml_text_is_a_config_or_a_config_error(tmp_path, text):
    p = tmp_path / "r.toml"
    p.write_text(text, newline="")  # the file holds exactly `text` (no newline translation)
    try:
        s, tables = load_config(p)
    except ConfigError as e:
        assert str(p) in str(e) or "[" in str(e)
        return
    assert isinstance(s, RaceSettings) and isinstance(tables, dict)
    tomllib.loads(text)  # it was valid TOML


def test_default_run_folder_with_other_files_is_refused(cli_error, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    folder = tmp_path / "runs" / "oval-oracle-constant-s3"
    folder.mkdir(parents=True)
    (folder / "notes.txt").write_text("keep me")
    msg = cli_error("race", "--track", "oval", "--controller", "oracle", "--scenario", "constant", "--seed", "3")
    assert "run folder runs/oval-oracle-constant-s3: holds files that are not a run's outputs" in msg
    assert [p.name for p in folder.iterdir()] == ["notes.txt"]
