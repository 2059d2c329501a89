"""Experiments: the race runner, metrics, outputs and plots, the reproduction sweep."""

from .runner import (
    CONTROLLERS,
    RaceResult,
    RaceSettings,
    load_config,
    run_race,
    write_outputs,
)

__all__ = ["CONTROLLERS", "RaceResult", "RaceSettings", "load_config", "run_race", "write_outputs"]
