import tomllib

import numpy as np
import pytest

from llampc.errors import ConfigError, LlampcInputError
from llampc.simulation import (
    FACTOR_NAMES,
    FrictionPatch,
    FrictionSchedule,
    Onset,
    list_scenarios,
    scenario_from_config,
    scenario_from_name,
)
from llampc.vehicle import ORCA

DF = FACTOR_NAMES.index("Df")
DT = 0.02


def history(n, lap_at=None, dt=DT):
    """Sample times k*dt, progress 1 m/s, one lap completed at step ``lap_at``."""
    k = np.arange(n)
    t = k * dt
    lap = np.zeros(n) if lap_at is None else (k >= lap_at).astype(float)
    return t, t.copy(), lap


def test_constant_is_one():
    f = scenario_from_name("constant").factors(*history(300, lap_at=10))
    assert f.shape == (300, 6) and np.all(f == 1.0)


def test_gradual_closed_form_after_lap_onset():
    k_on = 137
    f = scenario_from_name("gradual").factors(*history(1500, lap_at=k_on))
    k = np.arange(1500)
    expected = np.where(k >= k_on, (1 - 1 / 2600) ** np.maximum(k - k_on, 0), 1.0)
    np.testing.assert_allclose(f[:, DF], expected, rtol=1e-10)
    np.testing.assert_array_equal(f[:, FACTOR_NAMES.index("Dr")], f[:, DF])
    np.testing.assert_array_equal(f[:, :4], 1.0)  # B, C untouched by default
    # about -1.9 % per second
    assert 1 - f[k_on + 50, DF] == pytest.approx(0.0190, abs=3e-4)


def test_gradual_floor_and_other_parameters():
    sc = FrictionSchedule(kind="gradual", onset="t>=0", floor=0.5, applies_to=["Df", "Bf"])
    f = sc.factors(*history(5000))
    assert f[:, DF].min() == pytest.approx(0.5)
    np.testing.assert_array_equal(f[:, FACTOR_NAMES.index("Bf")], f[:, DF])
    np.testing.assert_array_equal(f[:, FACTOR_NAMES.index("Dr")], 1.0)


def test_sudden_drops_by_0628_in_10_steps_then_holds():
    f = FrictionSchedule(kind="sudden", onset="t>=1.0").factors(*history(200))[:, DF]
    t = np.arange(200) * DT
    assert np.all(f[t < 1.0 + 1e-9] == 1.0)
    after = t > 1.2 - 1e-9
    np.testing.assert_allclose(f[after], (21 / 22) ** 10, rtol=1e-10)
    assert (21 / 22) ** 10 == pytest.approx(0.628, abs=5e-4)
    # exactly one factor (21/22) per 0.02 s step in between
    np.testing.assert_allclose(f[50:61], (21 / 22) ** np.arange(11), rtol=1e-10)


def research_code_factor(n_steps: int, lo: float, hi: float, ts: float = DT) -> np.ndarray:
    """The public LLA-MPC research code's sudden drop (``update_friction``), as an oracle: at every
    step ``i`` with ``lo < i * Ts < hi`` (floating point) Df, Dr are multiplied by 21/22 before
    the step is simulated. Returns the factor in effect during each step."""
    out, f = np.ones(n_steps), 1.0
    for i in range(n_steps):
        if lo < i * ts < hi:
            f *= 21 / 22
        out[i] = f
    return out


@pytest.mark.parametrize("name, track, t0, kind", [
    ("paper-exp1", "ethz", 14.3, "gradual"), ("paper-exp1", "ethzmobil", 5.0, "gradual"),
    ("paper-exp2", "ethz", 14.3, "sudden"), ("paper-exp2", "ETHZMobil", 10.0, "sudden"),
    ("paper-exp3", "ethz", 3.3, "sudden"), ("paper-exp3", "ethzmobil", 5.0, "sudden"),
])
def test_paper_presets(name, track, t0, kind):
    sc = scenario_from_name(name, track)
    assert sc.kind == kind and sc.onset_condition == Onset("t", t0)
    t, s, lap = history(1200, lap_at=3)  # the lap event must not matter for a time onset
    f = sc.factors(t, s, lap)[:, DF]
    before = t < t0 - 1e-9
    assert np.all(f[before] == 1.0)
    i = np.searchsorted(t, t0 - 1e-9)
    if kind == "sudden":
        np.testing.assert_array_equal(f, research_code_factor(1200, t0, t0 + 0.2))
    else:
        np.testing.assert_allclose(f[i:], (1 - 1 / 2600) ** np.arange(1200 - i), rtol=1e-9)


# (preset, track): (multiplications, first and last step multiplied), counted by hand from
# lo < i * 0.02 < hi in floating point (ETHZ exp. 3: 165 * 0.02 = 3.3000000000000003 > 3.3).
SUDDEN_PRESET_STEPS = {
    ("paper-exp2", "ethz"): (9, 716, 724),
    ("paper-exp2", "ethzmobil"): (9, 501, 509),
    ("paper-exp3", "ethz"): (10, 165, 174),
    ("paper-exp3", "ethzmobil"): (9, 251, 259),
}


@pytest.mark.parametrize("key", list(SUDDEN_PRESET_STEPS))
def test_sudden_presets_multiply_as_the_research_code(key):
    n, first, last = SUDDEN_PRESET_STEPS[key]
    sc = scenario_from_name(*key)
    f = sc.factors(*history(1200))[:, DF]
    drops = np.flatnonzero(np.diff(np.concatenate([[1.0], f])) < 0)  # steps where a multiplication acts
    assert len(drops) == n and drops[0] == first and drops[-1] == last
    np.testing.assert_allclose(f[last:], (21 / 22) ** n, rtol=1e-14)  # n products vs a power
    # the plant's incremental evaluation agrees step for step
    state, t = sc.start(), np.arange(1200) * DT
    for k in range(first - 2, last + 3):
        state, fk = sc.advance(state, t[k], t[k], 0.0)
        assert fk[DF] == f[k]


def test_generic_sudden_is_ten_steps_wherever_the_onset_lies():
    for k_on in range(100, 160):  # every rounding of k * 0.02
        f = scenario_from_name("sudden").factors(*history(300, lap_at=k_on))[:, DF]
        drops = np.flatnonzero(np.diff(f) < 0) + 1
        np.testing.assert_array_equal(drops, np.arange(k_on + 1, k_on + 11))


def test_presets_fall_back_to_lap_onset_on_other_tracks():
    for name in ("paper-exp1", "paper-exp2", "paper-exp3"):
        assert scenario_from_name(name, "my_track").onset == "lap>=1"
        assert scenario_from_name(name, None).onset == "lap>=1"
    # a CSV path of a paper track keeps the paper onset
    assert scenario_from_name("paper-exp2", "/data/ethz.csv").onset == "t>=14.3"


def test_lap_onset_fires_when_lap_one_completes_and_latches():
    sc = scenario_from_name("sudden")
    t, s, lap = history(100, lap_at=40)
    lap[60:] = 0  # car backs over the line: the onset stays latched
    assert sc.onset_time(t, s, lap) == pytest.approx(t[40])
    f = sc.factors(t, s, lap)[:, DF]
    assert np.all(f[:41] == 1.0) and f[41] < 1.0
    np.testing.assert_allclose(f[50:], (21 / 22) ** 10, rtol=1e-10)
    assert sc.onset_time(*history(100)) is None


def test_progress_onset():
    sc = FrictionSchedule(kind="sudden", onset="s>=0.5")
    t, s, lap = history(100)
    assert sc.onset_time(t, s, lap) == pytest.approx(0.5)


def test_incremental_equals_batch():
    sc = FrictionSchedule(kind="gradual", onset="lap>=1", duration=1.0,
                          patches=[{"s_start": 0.3, "s_end": 0.9, "factor": 0.5, "ramp": 0.1}])
    rng = np.random.default_rng(3)
    n = 400
    t = np.arange(n) * DT
    s = np.cumsum(rng.uniform(0, 0.05, n))
    lap = np.floor(s / 2.0)
    batch = sc.factors(t, s, lap, length=2.0)
    state = sc.start()
    for k in range(n):
        state, f = sc.advance(state, t[k], s[k], lap[k], length=2.0)
        np.testing.assert_allclose(f, batch[k], rtol=1e-13)


def test_patches_apply_only_inside_their_interval():
    L = 10.0
    patch = FrictionPatch(s_start=2.0, s_end=4.0, factor=0.3)
    sc = FrictionSchedule(patches=[patch])
    s = np.linspace(0, 3 * L, 3001)
    f = sc.factors(np.zeros_like(s), s, np.zeros_like(s), length=L)[:, DF]
    s_lap = np.mod(s, L)
    inside = (s_lap >= 2.0) & (s_lap <= 4.0)
    np.testing.assert_array_equal(f[inside], 0.3)
    np.testing.assert_array_equal(f[~inside], 1.0)
    # smooth ramps stay inside, wrapping interval over the start line
    ramped = FrictionPatch(s_start=9.0, s_end=1.0, factor=0.5, ramp=0.5)
    w = ramped.weight(s, L)
    inside = (s_lap >= 9.0) | (s_lap <= 1.0)
    assert np.all(w[~inside] == 0.0)
    assert np.all(w[(s_lap >= 9.5) | (s_lap <= 0.5)] == pytest.approx(1.0))
    # continuous: the steepest smoothstep slope is 1.5 / ramp, sampled every 1 cm
    assert np.max(np.abs(np.diff(w))) <= 1.5 / 0.5 * 0.01 + 1e-9


def test_patches_need_a_length():
    sc = FrictionSchedule(patches=[{"s_start": 1.0, "s_end": 2.0}])
    with pytest.raises(ConfigError, match="length"):
        sc.factors([0.0], [1.5], [0])


def test_toml_round_trip():
    sc = FrictionSchedule(kind="gradual", onset="s>=3.5", factor=0.999, floor=0.4, name="wet race",
                          applies_to=("Df", "Dr", "Cf"),
                          patches=[FrictionPatch(1.0, 2.0, 0.5, 0.2), FrictionPatch(5.0, 1.0, 0.8)])
    text = sc.to_toml()
    back = scenario_from_config(tomllib.loads(text)["scenario"])
    assert back == sc
    toml = """
[scenario]
kind = "sudden"
onset = "t>=3.3"
patches = [{s_start = 1, s_end = 2, factor = 0.5}]
"""
    sc = scenario_from_config(tomllib.loads(toml)["scenario"])
    assert sc.rate == pytest.approx(1 - 1 / 22) and sc.patches[0].factor == 0.5
    assert scenario_from_config({"preset": "paper-exp1", "track": "ethz"}) == scenario_from_name("paper-exp1", "ethz")


@pytest.mark.parametrize("cfg, match", [
    ({"kind": "gradual", "factr": 0.99}, "unknown key 'factr'.*did you mean 'factor'"),
    ({"kind": "graduall"}, "unknown scenario kind.*did you mean 'gradual'.*known: constant, gradual, sudden"),
    ({"kind": "sudden", "onset": "lap 1"}, "onset"),
    ({"kind": "sudden", "factor": -0.5}, "factor"),
    ({"kind": "sudden", "factor": "0.5"}, "expected"),
    ({"kind": "sudden", "applies_to": ["Dff"]}, "did you mean 'Df'"),
    ({"patches": [{"s_start": 1, "s_end": 2, "factr": 0.5}]}, r"patches\[0\].*unknown key 'factr'"),
    ({"patches": [{"s_start": 1, "s_end": 1}]}, "empty"),
    ({"preset": "paper-exp9"}, "unknown scenario 'paper-exp9'.*known: constant"),
])
def test_bad_config_is_rejected(cfg, match):
    with pytest.raises(ConfigError, match=match):
        scenario_from_config(cfg)


def test_unknown_name_lists_known():
    with pytest.raises(LlampcInputError, match="known: " + ", ".join(list_scenarios())):
        scenario_from_name("sudenn")
    assert {"constant", "gradual", "sudden", "paper-exp1", "paper-exp2", "paper-exp3"} <= set(list_scenarios())


def test_apply_factors_scales_mu():
    from llampc.simulation import apply_factors
    p = apply_factors(ORCA, [1, 1, 1, 1, 0.6, 0.6])
    assert p.mu == pytest.approx(0.6 * ORCA.mu) and p.Bf == ORCA.Bf
