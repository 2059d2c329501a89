"""Friction schedules: how the plant's true tire parameters change over a race.

A :class:`FrictionSchedule` maps the simulation history -- sample times ``t`` [s], unwrapped
progress ``s`` [m] and completed laps ``lap`` -- to multiplicative factors on the tire parameters
``(Bf, Br, Cf, Cr, Df, Dr)`` (:data:`FACTOR_NAMES`; by default only ``Df`` and ``Dr`` change, so
``mu`` scales by the same factor). It is a frozen settings dataclass (TOML table ``[scenario]``)
with two equivalent evaluations:

* :meth:`FrictionSchedule.factors` -- batch, a pure function of a whole ordered history
  (arrays of shape ``(N,)``) returning ``(N, 6)`` factors;
* :meth:`FrictionSchedule.advance` -- incremental, ``(state, t, s, lap) -> (state', factors (6,))``
  with an immutable :class:`ScheduleState`; the plant uses it (O(1) per step) and a test checks it
  equals the batch form sample by sample.

Global change (``kind``)
------------------------
``constant``  factor 1.
``gradual``   ``factor ** ((t - t_on) / step_dt)`` for ``t >= t_on`` (default ``factor = 1 - 1/2600``
              per ``step_dt = 0.02`` s: about -1.9 %/s), optionally limited to ``duration`` seconds and
              bounded below by ``floor``.
``sudden``    multiply by ``factor`` (default ``1 - 1/22``) at every sample ``t_j = j * step_dt``
              (``j`` an integer, computed in floating point as ``j * step_dt``) that lies strictly
              inside ``(t_on, t_on + duration)``; constant afterwards. This is the research code's
              arithmetic (``if lo < i * Ts < hi: D *= 21/22``). The default ``duration = 0.21`` s
              holds 10 samples wherever the onset lies: ``(21/22)**10 = 0.628`` (about -37 %). The
              paper presets use the research code's window of 0.2 s, which holds 9 samples
              (``0.658``) on ETHZ exp. 2 and ETHZMobil exp. 2 and 3, and 10 (``0.628``) on ETHZ
              exp. 3, where ``165 * 0.02 = 3.3000000000000003 > 3.3``.

``linear``    falls linearly from 1 to ``factor`` (the *final* value, default 0.6) over ``duration``
              seconds after the onset, or over ``distance`` metres (or ``distance_laps`` track lengths)
              of progress after it; then stays at ``factor`` (bounded below by ``floor``).

``gradual`` is written in continuous time so that sampled every ``step_dt`` from the onset it is
the research code's "multiply by ``factor`` every step": ``factor**k`` after ``k`` steps.

Onset (``onset``)
-----------------
``"t>=T"`` (a time [s]), ``"lap>=N"`` (``N`` laps completed) or ``"s>=S"`` (unwrapped progress
[m]). A time onset starts at ``t_on = T``. An event onset is detected on the history: ``t_on`` is
the first sample time at which the condition holds, and it stays latched afterwards (a car that
reverses over the line does not undo it). Default ``"lap>=1"``: the moment lap 1 is completed, so
scenarios work on any track.

Patches (``patches``)
---------------------
A :class:`FrictionPatch` multiplies its parameters by ``factor`` while the car's within-lap
progress ``s mod length`` lies in ``[s_start, s_end]`` (an interval with ``s_start > s_end`` wraps
over the start line), on every lap. ``ramp > 0`` blends smoothly (C1 smoothstep) from 1 to
``factor`` over the first and last ``ramp`` metres *inside* the interval, so a patch never acts
outside it. Patches multiply with the global change and with each other; they need the track
length (pass ``length``).
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ..errors import ConfigError, LlampcInputError
from ..settings import (
    from_mapping,
    in_range,
    one_of,
    positive,
    setting,
    suggest,
    validate,
)
from ..vehicle import VehicleParams

FACTOR_NAMES: tuple[str, ...] = ("Bf", "Br", "Cf", "Cr", "Df", "Dr")
"""Parameters a schedule can scale, in the order of the factor vectors (= ``THETA_NAMES[:6]``)."""

KINDS = ("constant", "gradual", "sudden", "linear")
"""Kinds of global friction change."""

GRADUAL_FACTOR = 1.0 - 1.0 / 2600.0
"""Default per-step factor of ``gradual`` (per 0.02 s: about -1.9 %/s)."""
SUDDEN_FACTOR = 1.0 - 1.0 / 22.0
"""Default per-step factor of ``sudden``."""
SUDDEN_DURATION = 0.21
"""Default duration of ``sudden`` [s]: 10 samples of 0.02 s strictly inside it wherever the onset
lies (factor 0.628); half a step more than 0.2 s so that rounding of ``j * step_dt`` never moves
a sample across its end."""
LINEAR_FACTOR = 0.6
"""Default final factor of ``linear``."""
PAPER_SUDDEN_DURATION = 0.2
"""Duration of the paper presets' sudden drop [s]: the research code's window ``lo < t < hi``."""

_ONSET_RE = re.compile(r"^\s*(t|lap|s)\s*>=\s*([-+0-9.eE]+)\s*$")


# ---------------------------------------------------------------------------------------------
# onset
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Onset:
    """A parsed onset condition: ``variable >= value`` with variable ``"t"``, ``"lap"`` or ``"s"``."""

    variable: str
    value: float

    @classmethod
    def parse(cls, text: str) -> "Onset":
        """Parse ``"t>=14.3"``, ``"lap>=1"`` or ``"s>=5"`` (:class:`ConfigError` otherwise)."""
        m = _ONSET_RE.match(text) if isinstance(text, str) else None
        if m is None:
            raise ConfigError(f"onset {text!r}: expected 't>=SECONDS', 'lap>=N' or 's>=METRES'")
        try:
            value = float(m.group(2))
        except ValueError:
            raise ConfigError(f"onset {text!r}: {m.group(2)!r} is not a number") from None
        if not math.isfinite(value):
            raise ConfigError(f"onset {text!r}: value must be finite")
        return cls(m.group(1), value)

    def holds(self, t, s, lap):
        """Whether the condition holds at samples ``(t, s, lap)`` (arrays broadcast)."""
        v = {"t": t, "s": s, "lap": lap}[self.variable]
        return np.asarray(v, float) >= self.value

    def __str__(self) -> str:
        v = int(self.value) if self.variable == "lap" and float(self.value).is_integer() else self.value
        return f"{self.variable}>={v}"


def _check_onset(v):
    try:
        Onset.parse(v)
    except ConfigError as e:
        return str(e).split(": ", 1)[-1]
    return None


def _check_names(v):
    bad = [n for n in v if n not in FACTOR_NAMES]
    if bad:
        return f"has unknown parameter {bad[0]!r}{suggest(bad[0], FACTOR_NAMES)}; known: {', '.join(FACTOR_NAMES)}"
    if not v:
        return "must name at least one parameter"
    if len(set(v)) != len(v):
        return "must not repeat a parameter"
    return None


def _mask(names) -> np.ndarray:
    return np.array([n in names for n in FACTOR_NAMES])


# ---------------------------------------------------------------------------------------------
# patches
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FrictionPatch:
    """A wet or oily stretch: ``factor`` on ``applies_to`` while ``s mod length`` is in ``[s_start, s_end]``."""

    s_start: float = setting(0.0, "start of the stretch, arc length from the start line [m]", check=lambda v: None if v >= 0 else "must be >= 0")
    s_end: float = setting(1.0, "end of the stretch [m] (s_end < s_start wraps over the start line)", check=lambda v: None if v >= 0 else "must be >= 0")
    factor: float = setting(0.6, "multiplicative factor inside the stretch [-]", check=positive)
    ramp: float = setting(0.0, "length of the smooth blend inside each end of the stretch [m]", check=lambda v: None if v >= 0 else "must be >= 0")
    applies_to: list[str] | tuple[str, ...] = setting(("Df", "Dr"), "parameters scaled (of Bf, Br, Cf, Cr, Df, Dr)", check=_check_names)

    def __post_init__(self):
        object.__setattr__(self, "applies_to", tuple(self.applies_to))
        validate(self)
        if self.s_start == self.s_end:
            raise ConfigError(f"FrictionPatch: s_start = s_end = {self.s_start}: the stretch is empty")

    def weight(self, s, length: float) -> np.ndarray:
        """Blend weight in ``[0, 1]`` at unwrapped progress ``s`` [m] (shape of ``s``); 0 outside."""
        s_lap = np.mod(np.asarray(s, float), length)
        span = (self.s_end - self.s_start) % length
        pos = np.mod(s_lap - self.s_start, length)  # distance into the stretch
        inside = pos <= span
        if self.ramp > 0:
            a = np.clip(pos / self.ramp, 0.0, 1.0)
            b = np.clip((span - pos) / self.ramp, 0.0, 1.0)
            w = (a * a * (3 - 2 * a)) * (b * b * (3 - 2 * b))
        else:
            w = np.ones_like(pos)
        return np.where(inside, w, 0.0)

    def factors(self, s, length: float) -> np.ndarray:
        """Factors ``(..., 6)`` on :data:`FACTOR_NAMES` at progress ``s``."""
        w = self.weight(s, length)[..., None] * _mask(self.applies_to)
        return (1.0 - w) + self.factor * w  # exact 1 outside, exact factor in the full-effect part


# ---------------------------------------------------------------------------------------------
# schedule
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ScheduleState:
    """Incremental state of a schedule: the latched onset time (``None`` before the onset) and the
    progress at the onset (``linear`` over a distance)."""

    t_on: float | None = None
    s_on: float | None = None


@dataclass(frozen=True)
class FrictionSchedule:
    """A friction scenario (TOML table ``[scenario]``); see the module docstring for the laws."""

    kind: str = setting("constant", "global change: constant, gradual, sudden or linear", check=one_of(*KINDS))
    onset: str = setting("lap>=1", "when the change starts: 't>=SECONDS', 'lap>=N' or 's>=METRES'", check=_check_onset)
    factor: float | None = setting(None, "factor per step_dt (default: 1-1/2600 gradual, 1-1/22 sudden); linear: the final factor (default 0.6)", check=in_range(0.0, 1.0e6, lo_open=True))
    step_dt: float = setting(0.02, "the step the per-step factor refers to [s]", check=positive)
    duration: float | None = setting(None, "how long the change lasts [s] (default: unlimited gradual, 0.21 sudden: 10 steps)", check=lambda v: None if v >= 0 else "must be >= 0")
    distance: float | None = setting(None, "linear: the fall lasts this much progress after the onset [m] "
                                     "(instead of a duration)", check=positive)
    distance_laps: float | None = setting(None, "linear: the fall lasts this many track lengths of progress "
                                          "after the onset (needs the track length)", check=positive)
    floor: float = setting(0.0, "lowest value of the global factor [-]", check=lambda v: None if v >= 0 else "must be >= 0")
    applies_to: list[str] | tuple[str, ...] = setting(("Df", "Dr"), "parameters scaled (of Bf, Br, Cf, Cr, Df, Dr)", check=_check_names)
    patches: list | tuple = setting((), "friction patches (tables with s_start, s_end, factor, ramp, applies_to)")
    name: str = setting("", "label of the scenario (reports only)")

    def __post_init__(self):
        object.__setattr__(self, "applies_to", tuple(self.applies_to))
        patches = []
        for i, p in enumerate(self.patches):
            if isinstance(p, Mapping):
                p = from_mapping(FrictionPatch, p, where=f"patches[{i}]")
            elif not isinstance(p, FrictionPatch):
                raise ConfigError(f"patches[{i}]: expected a table, got {type(p).__name__}")
            patches.append(p)
        object.__setattr__(self, "patches", tuple(patches))
        validate(self)
        object.__setattr__(self, "_onset", Onset.parse(self.onset))
        object.__setattr__(self, "_mask", _mask(self.applies_to))
        self._check_linear()

    def _check_linear(self):
        spans = [n for n in ("duration", "distance", "distance_laps") if getattr(self, n) is not None]
        if self.kind != "linear":
            for n in ("distance", "distance_laps"):
                if getattr(self, n) is not None:
                    raise ConfigError(f"FrictionSchedule.{n}: only the kind 'linear' falls over a distance")
            return
        if len(spans) != 1:
            raise ConfigError("FrictionSchedule: kind 'linear' needs exactly one of duration, distance, "
                              f"distance_laps (got {', '.join(spans) or 'none'})")
        if self.factor is not None and self.factor > 1.0:
            raise ConfigError(f"FrictionSchedule.factor = {self.factor}: the final factor of 'linear' must be <= 1")

    # -- resolved defaults ----------------------------------------------------------------
    @property
    def rate(self) -> float:
        """The per-``step_dt`` factor in use (kind default when ``factor`` is unset)."""
        if self.factor is not None:
            return float(self.factor)
        return {"constant": 1.0, "gradual": GRADUAL_FACTOR, "sudden": SUDDEN_FACTOR,
                "linear": LINEAR_FACTOR}[self.kind]

    @property
    def active_duration(self) -> float:
        """How long the change lasts [s] (``inf`` for unlimited)."""
        if self.duration is not None:
            return float(self.duration)
        return SUDDEN_DURATION if self.kind == "sudden" else math.inf

    @property
    def onset_condition(self) -> Onset:
        return self._onset  # type: ignore[attr-defined]

    # -- evaluation ----------------------------------------------------------------------
    def global_factor(self, t, t_on) -> np.ndarray:
        """Global factor at times ``t`` given the onset time ``t_on`` (``None``/NaN: not yet)."""
        t = np.asarray(t, float)
        if self.kind == "constant" or t_on is None or np.isnan(t_on):
            return np.ones_like(t)
        if self.kind == "sudden":
            return np.maximum(self._sudden_factor(t, float(t_on)), self.floor)
        elapsed = np.clip(t - float(t_on), 0.0, self.active_duration)
        if self.kind == "linear":
            return self._linear_factor(elapsed / self.active_duration)
        return np.maximum(self.rate ** (elapsed / self.step_dt), self.floor)

    def _linear_factor(self, fraction) -> np.ndarray:
        """``linear``: 1 at fraction 0 of the fall, ``factor`` from fraction 1 on (bounded by ``floor``)."""
        fraction = np.clip(np.asarray(fraction, float), 0.0, 1.0)
        return np.maximum(1.0 - (1.0 - self.rate) * fraction, self.floor)

    def _by_distance(self) -> bool:
        return self.kind == "linear" and self.duration is None

    def _span_m(self, length) -> float:
        """The distance of a ``linear`` fall [m] (``distance``, or ``distance_laps`` track lengths)."""
        if self.distance is not None:
            return float(self.distance)
        if length is None or not (length > 0):
            raise ConfigError("FrictionSchedule.distance_laps needs the track length (simulate with a track)")
        return float(self.distance_laps) * float(length)

    def _distance_factor(self, s, s_on, length) -> np.ndarray:
        s = np.asarray(s, float)
        if s_on is None or np.isnan(s_on):
            return np.ones_like(s)
        return self._linear_factor((s - float(s_on)) / self._span_m(length))

    def _sudden_factor(self, t: np.ndarray, t_on: float) -> np.ndarray:
        """``factor`` multiplied in once per sample ``j * step_dt`` strictly inside
        ``(t_on, t_on + duration)`` and ``<= t``: repeated products, as the research code."""
        hi = t_on + self.active_duration
        last = min(hi, float(np.max(t, initial=t_on)))  # no sample past the history matters
        j = np.arange(math.floor(t_on / self.step_dt), math.floor(last / self.step_dt) + 2)
        tj = j * self.step_dt  # as the research code: integer times float, in floating point
        tj = tj[(tj > t_on) & (tj < hi)]
        products = np.cumprod(np.concatenate([[1.0], np.full(tj.size, self.rate)]))
        return products[np.searchsorted(tj, t, side="right")]

    def onset_time(self, t, s, lap) -> float | None:
        """Onset time [s] on an ordered history (arrays ``(N,)``), ``None`` if not reached."""
        on = self.onset_condition
        if on.variable == "t":
            return on.value
        hit = np.flatnonzero(on.holds(t, s, lap))
        return float(np.asarray(t, float).reshape(-1)[hit[0]]) if hit.size else None

    def factors(self, t, s, lap, length: float | None = None) -> np.ndarray:
        """Factors ``(N, 6)`` on :data:`FACTOR_NAMES` for an ordered history of ``N`` samples.

        ``t`` [s], ``s`` unwrapped progress [m], ``lap`` completed laps, each of shape ``(N,)``;
        ``length`` [m] is the track length (needed only with patches). Pure: the same history
        always gives the same factors.
        """
        t, s, lap = (np.atleast_1d(np.asarray(a, float)) for a in (t, s, lap))
        t_on = self.onset_time(t, s, lap)
        if self._by_distance():
            after = np.flatnonzero(t >= t_on) if t_on is not None else np.zeros(0, int)
            s_on = float(s[after[0]]) if after.size else None
            g = self._distance_factor(s, s_on, length)
        else:
            g = self.global_factor(t, t_on)
        out = np.where(self._mask, g[:, None], 1.0)  # type: ignore[attr-defined]
        return out * self._patch_factors(s, length)

    def start(self) -> ScheduleState:
        """Initial incremental state (no onset seen)."""
        return ScheduleState(self.onset_condition.value if self.onset_condition.variable == "t" else None)

    def advance(self, state: ScheduleState, t: float, s: float, lap: float,
                length: float | None = None) -> tuple[ScheduleState, np.ndarray]:
        """One sample of the history: returns the new state and the factors ``(6,)`` at it."""
        if state.t_on is None and bool(self.onset_condition.holds(t, s, lap)):
            state = ScheduleState(float(t), float(s))
        elif state.t_on is not None and state.s_on is None and t >= state.t_on:  # a time onset
            state = ScheduleState(state.t_on, float(s))
        if self._by_distance():
            g = float(self._distance_factor(s, state.s_on, length))
        else:
            g = float(self.global_factor(t, state.t_on))
        out = np.where(self._mask, g, 1.0)  # type: ignore[attr-defined]
        return state, out * self._patch_factors(np.float64(s), length)

    def _patch_factors(self, s, length):
        out = np.ones(np.shape(s) + (len(FACTOR_NAMES),))
        if not self.patches:
            return out
        if length is None or not (length > 0):
            raise ConfigError("friction patches need the track length (simulate with a track)")
        for p in self.patches:
            out = out * p.factors(s, length)
        return out

    # -- helpers -------------------------------------------------------------------------
    def to_config(self) -> dict[str, Any]:
        """A plain mapping that :func:`scenario_from_config` turns back into this schedule."""
        d: dict[str, Any] = {"kind": self.kind, "onset": self.onset, "step_dt": self.step_dt,
                             "floor": self.floor, "applies_to": list(self.applies_to)}
        if self.factor is not None:
            d["factor"] = self.factor
        for key in ("duration", "distance", "distance_laps"):
            if getattr(self, key) is not None:
                d[key] = getattr(self, key)
        if self.name:
            d["name"] = self.name
        if self.patches:
            d["patches"] = [dict(dataclasses.asdict(p), applies_to=list(p.applies_to)) for p in self.patches]
        return d

    def to_toml(self) -> str:
        """The schedule as a TOML ``[scenario]`` table (readable by ``tomllib``)."""
        lines = ["[scenario]"]
        cfg = self.to_config()
        patches = cfg.pop("patches", [])
        lines += [f"{k} = {_toml_value(v)}" for k, v in cfg.items()]
        for p in patches:
            lines += ["", "[[scenario.patches]]"] + [f"{k} = {_toml_value(v)}" for k, v in p.items()]
        return "\n".join(lines) + "\n"


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def apply_factors(base: VehicleParams, factors) -> VehicleParams:
    """``base`` with its tire parameters multiplied by ``factors`` (6,) on :data:`FACTOR_NAMES`."""
    f = np.asarray(factors, float)
    return base.scaled(**{n: float(f[i]) for i, n in enumerate(FACTOR_NAMES) if f[i] != 1.0})


# ---------------------------------------------------------------------------------------------
# named scenarios
# ---------------------------------------------------------------------------------------------
_PAPER_ONSETS = {
    # experiment: {track: onset time [s]}  (paper Sec. V / research code)
    "paper-exp1": ("gradual", {"ethz": 14.3, "ethzmobil": 5.0}),
    "paper-exp2": ("sudden", {"ethz": 14.3, "ethzmobil": 10.0}),
    "paper-exp3": ("sudden", {"ethz": 3.3, "ethzmobil": 5.0}),
}

_DESCRIPTIONS = {
    "constant": "nominal friction throughout",
    "gradual": "Df, Dr x (1-1/2600) per 0.02 s (~-1.9 %/s) from the completion of lap 1",
    "sudden": "Df, Dr x (1-1/22) at each of the 10 steps after the completion of lap 1 (x0.628)",
    "linear-decay": "from the completion of lap 1, Df, Dr (the tyres' peak friction) fall linearly to 0.6 x "
                    "nominal over the next lap's distance, then stay",
    "paper-exp1": "paper Exp. 1: gradual from t = 14.3 s (ETHZ) / 5 s (ETHZMobil)",
    "paper-exp2": "paper Exp. 2: x(1-1/22) at each step in 14.3 < t < 14.5 s (ETHZ) / 10 < t < 10.2 s "
                  "(ETHZMobil): 9 steps, x0.658",
    "paper-exp3": "paper Exp. 3: the same early, in 3.3 < t < 3.5 s (ETHZ: 10 steps by rounding, x0.628) / "
                  "5 < t < 5.2 s (ETHZMobil: 9 steps, x0.658)",
}


def list_scenarios() -> list[str]:
    """Names accepted by :func:`scenario_from_name`."""
    return list(_DESCRIPTIONS)


def describe_scenarios() -> dict[str, str]:
    """``{name: one-line description}`` of the named scenarios."""
    return dict(_DESCRIPTIONS)


def _track_key(track_name: str | None) -> str:
    return re.sub(r"[^a-z0-9]", "", (track_name or "").lower().rsplit("/", 1)[-1].removesuffix(".csv"))


def scenario_from_name(name: str, track_name: str | None = None) -> FrictionSchedule:
    """A named scenario (see :func:`list_scenarios`).

    The ``paper-exp*`` presets use the paper's onset times on ``ethz`` and ``ethzmobil``
    (``track_name`` compared case-insensitively, a ``.csv`` path's stem works too); on any other
    track they fall back to the lap-event onset ``lap>=1`` (the moment lap 1 is completed).
    """
    if name not in _DESCRIPTIONS:
        raise LlampcInputError(f"unknown scenario {name!r}{suggest(name, _DESCRIPTIONS)}; "
                               f"known: {', '.join(_DESCRIPTIONS)}")
    if name in ("constant", "gradual", "sudden"):
        return FrictionSchedule(kind=name, name=name)
    if name == "linear-decay":
        return FrictionSchedule(kind="linear", onset="lap>=1", factor=LINEAR_FACTOR, distance_laps=1.0, name=name)
    kind, onsets = _PAPER_ONSETS[name]
    t0 = onsets.get(_track_key(track_name))
    onset = f"t>={t0}" if t0 is not None else "lap>=1"
    duration = PAPER_SUDDEN_DURATION if kind == "sudden" else None
    return FrictionSchedule(kind=kind, onset=onset, duration=duration, name=name)


def scenario_from_config(config: Mapping[str, Any], where: str = "[scenario]") -> FrictionSchedule:
    """A schedule from a ``[scenario]`` table, strictly (unknown keys -> :class:`ConfigError`).

    A table ``{"preset": "paper-exp1", "track": "ethz"}`` is the named scenario instead; a
    ``kind`` outside ``constant/gradual/sudden`` is rejected with the list of known kinds.
    """
    if not isinstance(config, Mapping):
        raise ConfigError(f"{where}: expected a table, got {type(config).__name__}")
    if "preset" in config:
        extra = set(config) - {"preset", "track"}
        if extra:
            raise ConfigError(f"{where}: with 'preset' only 'track' may be given, not {sorted(extra)}")
        try:
            return scenario_from_name(config["preset"], config.get("track"))
        except LlampcInputError as e:  # an unknown name
            raise ConfigError(f"{where}: {e}") from None
    kind = config.get("kind", "constant")
    if kind not in KINDS:
        raise ConfigError(f"{where}.kind = {kind!r}: unknown scenario kind{suggest(str(kind), KINDS)}; "
                          f"known: {', '.join(KINDS)} (named scenarios: {', '.join(list_scenarios())})")
    return from_mapping(FrictionSchedule, config, where=where)
