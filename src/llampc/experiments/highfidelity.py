"""The high-fidelity experiment's car: planning and race tables for a full-size vehicle preset.

Until the planner is scale-free (issue 14) a full-size circuit is planned with explicit race-line
settings: node spacing 2 m, trust region 2 m, length weight 0 (no homotopy), the line kept the car's
half-width plus :data:`LINE_ALLOWANCE` from each border; speed profiles on a friction grid up to
1.3 with a cornering analysis up to :data:`V_MAX` m/s.
"""

from __future__ import annotations

from ..adaptation.lookback import PLAIN_ESTIMATE

LINE_ALLOWANCE = 0.6
"""Clearance [m] of the race line beyond the car's half-width (TUM's lines keep about 0.6 m)."""
CORRIDOR_MARGIN = 0.2
"""Margin [m] of the MPC corridor beyond the full-size car's half-width."""
MPC_WEIGHTS = {"q": 1.0, "q_terminal": 5.0, "r_delta": 3000.0}
"""The full-size car's MPC weights: position errors [1/m^2] about the ORCA weights (2000) scaled by the
square of the ratio of the cars' sizes (about 1/40 in length); a steering-increment weight [1/rad^2]
3000 x the ORCA car's former 1 (its default is 0.3 since 2026-12-17), since a front-wheel angle turns a
car at 40 m/s far harder than the 1:43 car at 3 m/s (with ORCA's weights, 50 or 500, the closed loop
weaves and spins on the straights; see benchmarks/README.md)."""
SPEED_SCALE = 0.85
"""The full-size car's factor on the planned speed profile when the race keeps the default (the
bicycle's braking and the plant's ABS braking in a turn differ: see benchmarks/README.md)."""
LLA_SPEED_SCALE = 0.8
"""The LLA-MPC's factor on the planned speed profile in a high-fidelity race (the Oracle's and the
nominal MPC's: :data:`SPEED_SCALE`): a margin for the friction estimate. With :data:`MU_FAMILY` the
estimate meets the issue's friction target at this scale and the races are a little shorter than the
bank's at 0.75; at the Oracle's scale the estimate reads lower (see benchmarks/README.md, "Gated
family friction estimate")."""
MU_FAMILY = "stiffness"
"""The full-size LLA-MPC's friction estimate (``[lookback] mu_family``): the ``stiffness`` structure's
one-parameter friction family fitted on part-throttle and coasting turns only
(:class:`~llampc.adaptation.FamilyFrictionEstimator`); the bank's own estimate is compressed towards its
prior's middle on this plant (benchmarks/README.md, "Gated family friction estimate")."""
HIFI_LOOKBACK = {"mu_family": MU_FAMILY, **PLAIN_ESTIMATE}
"""The full-size LLA-MPC's ``[lookback]`` defaults: :data:`MU_FAMILY`, and the bank estimate's smoothing
and the MPC's model as they were measured on this plant (the 1:43 car's slow estimate and its
friction-scaled model, the package's defaults since 2026-12-17, were not)."""
LLA_BANK_SIZE = 5000
"""Models in the LLA bank of a high-fidelity race: the friction-ellipse structure runs on the numpy
kernel (not the compiled one), so a bank of this size keeps the step within the period."""
HORIZON = 30
"""The MPC horizon [steps] of a full-size race configuration (0.6 s; set the race's ``horizon``)."""
V_MAX = 50.0
"""Top of the cornering analysis' speed grid [m/s], which caps the planned speed (times the speed
scale: 42.5 m/s). The car's top speed is 50.8 m/s; near it the closed loop on the multibody plant
was seen to lose the car on a straight (benchmarks/README.md)."""


def planning_settings(vehicle):
    """The :class:`~llampc.planning.cache.PlanningSettings` of a full-size circuit for ``vehicle``."""
    from ..planning.cache import PlanningSettings
    from ..planning.raceline import RaceLineSettings
    from ..planning.speed_profile import SpeedProfileSettings

    rl = RaceLineSettings(margin=vehicle.half_width + LINE_ALLOWANCE, step=2.0, trust=2.0, length_weight=0.0,
                          homotopy=())
    return PlanningSettings(raceline=rl, speed=SpeedProfileSettings(mu_max=1.3, v_max=V_MAX))


def plan_fullsize(track, vehicle, planner_settings=None, progress: bool = False):
    """``(raceline, library)`` of ``track`` for ``vehicle`` (the min-curvature reference; cached)."""
    from ..errors import ConfigError
    from ..planning.cache import plan_track

    if planner_settings is not None and planner_settings.reference != "min-curvature":
        raise ConfigError(f"[planner].reference = {planner_settings.reference!r}: the {vehicle.name} car plans "
                          "the min-curvature reference only")
    return plan_track(track, planning_settings(vehicle), params=vehicle.params, limits=vehicle.limits,
                      progress=progress)


def vehicle_tables(tables: dict, vehicle, speed_scale: float | None = None) -> dict:
    """``tables`` with the ``[planner]``, ``[mpc]`` and ``[lookback]`` defaults of ``vehicle`` (its
    half-width, corridor margin, the min-curvature reference, :data:`MPC_WEIGHTS`, the friction-scaled
    MPC model (``[mpc] friction_scaled``: the Oracle's rule at the given parameters' friction; the
    estimate sets the friction, the plant's tyre the shape), the friction estimate :data:`MU_FAMILY`
    and :data:`SPEED_SCALE` when the race's ``speed_scale`` is the default 1) where the tables do not
    set them; unchanged for ``orca``."""
    if vehicle.name == "orca":
        return tables
    planner = dict(tables.get("planner", {}))
    planner.setdefault("half_width", vehicle.half_width)
    planner.setdefault("boundary_margin", CORRIDOR_MARGIN)
    planner.setdefault("reference", "min-curvature")
    planner.setdefault("min_speed", 3.0)
    if speed_scale is None or speed_scale == 1.0:  # the race's default speed scale: the car's own
        planner.setdefault("speed_scale", SPEED_SCALE)
    mpc = dict(tables.get("mpc", {}))
    for key, value in MPC_WEIGHTS.items():
        mpc.setdefault(key, value)
    mpc.setdefault("friction_scaled", True)
    lookback = dict(tables.get("lookback", {}))
    for key, value in HIFI_LOOKBACK.items():
        lookback.setdefault(key, value)
    return dict(tables, planner=planner, mpc=mpc, lookback=lookback)


def race_settings(track, controller: str, seed: int = 0, laps: int = 3, bank_size: int = LLA_BANK_SIZE,
                  **overrides):
    """The :class:`~llampc.experiments.runner.RaceSettings` of one race of the high-fidelity experiment:
    ``track`` (a TUM circuit CSV) on the multibody plant under ``linear-decay``, with the full-size
    car's horizon, a time limit of 200 s per lap, the 100 best models, a window of 25 and, for
    LLA-MPC, the speed scale :data:`LLA_SPEED_SCALE`; ``overrides`` replace any of these fields."""
    from .runner import RaceSettings

    fields = dict(track=str(track), controller=controller, scenario="linear-decay", laps=laps, seed=seed,
                  plant="commonroad-mb", plant_substeps=4, horizon=HORIZON, bank_size=bank_size,
                  max_time=200.0 * laps, model_top_k=100, window=25)
    if controller == "lla":
        fields["speed_scale"] = LLA_SPEED_SCALE
    fields.update(overrides)
    return RaceSettings(**fields)
