"""Simulation: friction schedules and scenarios, the plant (accurate RK4), the Gymnasium env."""

from .env import ENV_ID, RacingEnv, register_env
from .friction import (
                       FACTOR_NAMES,
                       KINDS,
                       FrictionPatch,
                       FrictionSchedule,
                       Onset,
                       ScheduleState,
                       apply_factors,
                       describe_scenarios,
                       list_scenarios,
                       scenario_from_config,
                       scenario_from_name,
)
from .plant import (
                       BACKENDS,
                       SimulationError,
                       Simulator,
                       StepResult,
                       make_stepper,
                       start_state,
)

register_env()

__all__ = [
    "FACTOR_NAMES", "KINDS", "FrictionPatch", "FrictionSchedule", "Onset", "ScheduleState",
    "apply_factors", "describe_scenarios", "list_scenarios", "scenario_from_config",
    "scenario_from_name", "BACKENDS", "SimulationError", "Simulator", "StepResult", "make_stepper",
    "start_state", "ENV_ID", "RacingEnv", "register_env",
]
