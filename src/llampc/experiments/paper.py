"""The paper's published numbers (Tables II and III of the LLA-MPC paper), carried in the package.

``src/llampc/data/paper_tables.csv`` holds one metric per row: ``track, experiment, metric`` and one
column per controller of the paper (``oracle, lla_20k, lla_10k, apacrace``); an empty cell is the
paper's "x" (APACRace did not finish). ``experiment`` is ``1``, ``2``, ``3`` or ``all`` (the average
compute time row).
"""

from __future__ import annotations

import csv
import functools
import io
from importlib import resources

from ..tracks import PAPER_TRACKS  # noqa: F401 - the tracks of the paper's tables, re-exported

EXPERIMENTS = {1: "paper-exp1", 2: "paper-exp2", 3: "paper-exp3"}
"""Experiment number of the paper -> scenario name (see ``llampc race --list-scenarios``)."""

METRICS = ("lap1_s", "lap2_s", "lap3_s", "violation_s", "mean_deviation_m")
"""Per-experiment metrics of the paper's tables, in the paper's row order."""

COMPUTE_METRIC = "avg_compute_time_s"
"""The per-track row of the tables (experiment ``all``): average compute time per step [s]."""

METRIC_LABELS = {
    "lap1_s": "Lap 1 time [s]", "lap2_s": "Lap 2 time [s]", "lap3_s": "Lap 3 time [s]",
    "violation_s": "Violation time [s]", "mean_deviation_m": "Mean deviation [m]",
    "avg_compute_time_s": "Avg. compute time [s]",
}

PAPER_COLUMNS = {"oracle": "oracle", "lla20k": "lla_20k", "lla10k": "lla_10k", "apacrace": "apacrace"}
"""Our controller key (see :mod:`llampc.experiments.sweep`) -> column of the paper's tables.
Controllers not listed here (``nominal``) have no published numbers."""


@functools.lru_cache(maxsize=1)
def _rows() -> tuple[dict, ...]:
    text = resources.files("llampc").joinpath("data", "paper_tables.csv").read_text(encoding="utf-8")
    return tuple(csv.DictReader(io.StringIO(text)))


@functools.lru_cache(maxsize=1)
def paper_table() -> dict:
    """``{(track, experiment, metric, column): value}`` for every published number.

    ``experiment`` is an int (1..3) or ``"all"``; ``column`` is a paper column name
    (``oracle, lla_20k, lla_10k, apacrace``); cells the paper marks "x" are absent.
    """
    out = {}
    for r in _rows():
        exp = r["experiment"]
        exp = int(exp) if exp.isdigit() else exp
        for col in PAPER_COLUMNS.values():
            v = (r.get(col) or "").strip()
            if v:
                out[(r["track"], exp, r["metric"], col)] = float(v)
    return out


def paper_value(track: str, experiment, metric: str, controller_key: str) -> float | None:
    """The paper's number for our controller ``controller_key`` (e.g. ``"lla20k"``), or ``None``.

    ``None`` when the paper has no such number: another track, a controller the paper did not run
    (``nominal``, other bank sizes), or a cell marked "x" (did not finish).
    """
    col = PAPER_COLUMNS.get(controller_key)
    if col is None:
        return None
    return paper_table().get((str(track).lower(), experiment, metric, col))
