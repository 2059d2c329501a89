"""Build a controller by name from race settings (one NMPC per prediction-model structure)."""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from ..errors import ConfigError
from ..settings import from_mapping
from ..vehicle import ORCA
from .controllers import (
    LLAController,
    NominalController,
    OracleController,
    OracleSettings,
)
from .models import PredictionModel
from .mpc import NMPC, MPCSettings

BANK_THREADS_ENV = "LLAMPC_BANK_THREADS"
"""Environment variable with the bank kernel's thread count for controllers built here (when the
``[lookback]`` table does not set ``threads``). The reproduction sweep sets it in its worker
processes to ``cpu_count // workers``, so that parallel races do not wait for each other's threads
(see benchmarks/README.md); the results do not depend on it."""


def bank_threads_from_env() -> int | None:
    """``$LLAMPC_BANK_THREADS`` as a thread count >= 1, None when unset."""
    raw = os.environ.get(BANK_THREADS_ENV, "").strip()
    if not raw:
        return None
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        raise ConfigError(f"${BANK_THREADS_ENV} must be an integer >= 1, got {raw!r}")
    return n


def mpc_settings(settings, tables) -> MPCSettings:
    table = dict(tables.get("mpc", {}))
    table.setdefault("horizon", settings.horizon)
    table.setdefault("solver", settings.mpc_solver)
    table.setdefault("Ts", settings.dt)
    return from_mapping(MPCSettings, table, where="[mpc]")


def lookback_settings(settings, tables):
    """The look-back's :class:`~llampc.adaptation.LookBackSettings`: the ``[lookback]`` table with the
    race's ``window``, ``dt`` and ``bank_backend``."""
    from ..adaptation import LookBackSettings

    table = dict(tables.get("lookback", {}))
    table.update(window=settings.window, dt=settings.dt, backend=settings.bank_backend)
    return from_mapping(LookBackSettings, table, where="[lookback]")


def planner_settings(settings, tables):
    """The :class:`~llampc.planning.reference.PlannerSettings` of a race: the ``[planner]`` table
    with the race's ``speed_scale`` unless the table sets it."""
    from ..planning.reference import PlannerSettings

    ps = dict((tables or {}).get("planner", {}))
    ps.setdefault("speed_scale", settings.speed_scale)
    return from_mapping(PlannerSettings, ps, where="[planner]")


def build_planner(settings, tables, track, raceline, library):
    from ..planning.reference import Planner

    return Planner(raceline, library, track, settings.horizon, settings.dt, planner_settings(settings, tables))


def build_refiner(tables, bounds, seed: int, lookback, nominal=ORCA):
    """The refiner of the ``[refine]`` table (``None`` unless ``enabled``): a bank refiner with its own
    generator, seeded from the race's seed (the bank's sampling does not change), or the local fit."""
    from ..adaptation.fit import WindowFit
    from ..adaptation.refine import BankRefiner, RefineSettings

    rs = from_mapping(RefineSettings, tables.get("refine", {}), where="[refine]")
    if not rs.enabled:
        return None
    if rs.method == "fit":
        lb = lookback.settings
        return WindowFit(rs, bounds.box(nominal), lookback.bank.consts, lookback.weights, lb.dt, lb.substeps)
    return BankRefiner(rs, bounds.box(nominal), np.random.default_rng([seed, 15]))


def friction_estimator(settings, lookback, nominal):
    """LLA-MPC's friction estimator: the bank's ``mu_top_k`` best models smoothed by ``gamma``, or with
    ``[lookback] mu_family`` the gated family fit (it has no ``K``: no drop detector)."""
    from ..adaptation import FamilyFrictionEstimator, FrictionEstimator

    if lookback.settings.mu_family != "off":
        return FamilyFrictionEstimator.from_lookback(lookback, nominal)
    return FrictionEstimator(gamma=settings.gamma, mu0=1.0, K=min(settings.mu_top_k, settings.bank_size),
                             warmup=lookback.settings.mu_warmup)


def build_controller(settings, tables, track, raceline, library, vehicle=None):
    """The controller ``settings.controller`` with its NMPC and planner.

    ``tables`` may hold ``mpc``, ``planner``, ``bank``, ``lookback`` settings tables; ``vehicle``
    is the :class:`~llampc.vehicle.presets.VehiclePreset` (default ``orca``): its nominal bicycle,
    limits and default bank prior.
    """
    from ..vehicle.presets import get_preset

    tables = tables or {}
    vehicle = vehicle if vehicle is not None else get_preset("orca")
    params, limits = vehicle.params, vehicle.limits
    ms = mpc_settings(settings, tables)
    planner = build_planner(settings, tables, track, raceline, library)
    name = settings.controller
    if name == "apacrace":
        if params is not ORCA:
            raise ConfigError(f"the apacrace controller supports the orca car only, not {vehicle.name!r}")
        from .apacrace import build_apacrace

        return build_apacrace(settings, tables, planner, ms)
    # the bank and the NMPC must predict with the same integrator: one substeps setting for both
    lb = lookback_settings(settings, tables)
    model = PredictionModel.from_structure("dynamic", params.fixed, substeps=lb.substeps)
    if params is not ORCA:
        model = dataclasses.replace(model, p_nominal=params.theta.copy())
    nmpc = NMPC(ms, model, limits)
    if name == "nominal":
        return NominalController(nmpc, planner, params)
    if name == "oracle":
        oracle = from_mapping(OracleSettings, tables.get("oracle", {}), where="[oracle]")
        return OracleController(nmpc, planner, oracle.truth_delay)
    if name == "lla":
        from ..adaptation import BankBounds, LookBack, sample_bank

        bank_table = dict(tables.get("bank", {}))
        bounds = (from_mapping(BankBounds, bank_table, where="[bank]") if bank_table
                  else BankBounds() if params is ORCA else vehicle.bank_bounds())
        rng = np.random.default_rng(settings.seed)
        bank = sample_bank(settings.bank_size, bounds, rng, nominal=params)
        if "threads" not in tables.get("lookback", {}) and bank_threads_from_env() is not None:
            lb = dataclasses.replace(lb, threads=bank_threads_from_env())
        lookback = LookBack.from_settings(bank, lb)
        ctrl = LLAController(nmpc, planner, lookback, friction_estimator(settings, lookback, params), params,
                             model_top_k=min(settings.model_top_k, settings.bank_size),
                             refiner=build_refiner(tables, bounds, settings.seed, lookback, params))
        ctrl.info = {"bank_backend": getattr(lookback, "backend_name", settings.bank_backend)}
        return ctrl
    raise ConfigError(f"unknown controller {name!r}")
