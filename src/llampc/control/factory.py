"""Build a controller by name from race settings (one NMPC per prediction-model structure)."""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError
from ..settings import from_mapping
from ..vehicle import ORCA, ORCA_LIMITS
from .controllers import LLAController, NominalController, OracleController
from .models import PredictionModel
from .mpc import NMPC, MPCSettings


def mpc_settings(settings, tables) -> MPCSettings:
    table = dict(tables.get("mpc", {}))
    table.setdefault("horizon", settings.horizon)
    table.setdefault("solver", settings.mpc_solver)
    table.setdefault("Ts", settings.dt)
    return from_mapping(MPCSettings, table, where="[mpc]")


def build_planner(settings, tables, track, raceline, library):
    from ..planning.reference import Planner, PlannerSettings

    ps = dict(tables.get("planner", {}))
    ps.setdefault("speed_scale", settings.speed_scale)
    return Planner(raceline, library, track, settings.horizon, settings.dt,
                   from_mapping(PlannerSettings, ps, where="[planner]"))


def build_controller(settings, tables, track, raceline, library):
    """The controller ``settings.controller`` with its NMPC and planner.

    ``tables`` may hold ``mpc``, ``planner``, ``bank``, ``lookback`` settings tables.
    """
    tables = tables or {}
    ms = mpc_settings(settings, tables)
    planner = build_planner(settings, tables, track, raceline, library)
    name = settings.controller
    if name == "apacrace":
        from .apacrace import build_apacrace

        return build_apacrace(settings, tables, planner, ms)
    # the bank and the NMPC must predict with the same integrator: one substeps setting for both
    substeps = int(tables.get("lookback", {}).get("substeps", 1))
    nmpc = NMPC(ms, PredictionModel.from_structure("dynamic", ORCA.fixed, substeps=substeps), ORCA_LIMITS)
    if name == "nominal":
        return NominalController(nmpc, planner, ORCA)
    if name == "oracle":
        return OracleController(nmpc, planner)
    if name == "lla":
        from ..adaptation import BankBounds, FrictionEstimator, LookBack, sample_bank

        bank_table = dict(tables.get("bank", {}))
        bounds = from_mapping(BankBounds, bank_table, where="[bank]") if bank_table else BankBounds()
        rng = np.random.default_rng(settings.seed)
        bank = sample_bank(settings.bank_size, bounds, rng)
        lb_table = dict(tables.get("lookback", {}))
        lookback = LookBack(bank, window=settings.window, backend=settings.bank_backend, dt=settings.dt,
                            **lb_table)
        estimator = FrictionEstimator(gamma=settings.gamma, mu0=1.0, K=min(settings.mu_top_k, settings.bank_size))
        ctrl = LLAController(nmpc, planner, lookback, estimator, ORCA)
        ctrl.info = {"bank_backend": getattr(lookback, "backend_name", settings.bank_backend)}
        return ctrl
    raise ConfigError(f"unknown controller {name!r}")
