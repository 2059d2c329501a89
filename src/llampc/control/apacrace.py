"""APACRace baseline controller (Kalaria, Lin, Dolan, ICRA 2024) on this package's machinery.

What it does
------------
* Every step, the measured transition ``(x_prev, u_prev, x)`` trains an
  :class:`~llampc.adaptation.elm.OnlineELM` (ELM lateral-force curves front/rear plus learned
  ``c0``, ``c2``; exact sliding-window ridge least squares over 410 samples, first fit after 12).
* Data-collection phase (``collect_time`` = 8 s, counted from the start of the race): the NMPC
  predicts with the kinematic bicycle (``PredictionModel.from_structure("kinematic")``, with the
  nominal ``Cr0, Cr2``) and the planner gets ``collect_mu`` (default 0.6, see difference 8).
* Afterwards: a second NMPC, built once at construction, predicts with the ELM model (its
  ``p = OnlineELM.params_vector()`` changes every step without rebuilding anything) and the
  planner gets the ELM's ``mu_hat = (Df_hat + Dr_hat)/(m g)``.

Two models, exactly two solvers, both built in :func:`build_apacrace`; the same planner and
NMPC settings as the other controllers (:mod:`llampc.control.controllers`).

Where this baseline differs from the APACRace paper / reference code, and why
------------------------------------------------------------------------------
1. *Training*: the reference trains the network by SGD with momentum (50 iterations per step,
   lr 0.002) through a two-substep Euler rollout. We fix the hidden layer (as the ELM of the
   paper) and solve for the output weights exactly: with the midpoint relation over one step
   the targets are linear in them, so ridge least squares over the window is the global optimum
   of the same loss family, deterministic and cheap. SGD would only add tuning noise to the
   comparison.
2. *Hidden layer*: 30 odd-symmetric tanh features per tire (``F(-alpha) = -F(alpha)``) instead of
   6 ReLU units with hand-set biases; the symmetry is a tire fact and halves the data needed.
3. *Slip clipping*: the ELM's slip inputs are clipped to the range the window covered (the
   reference code evaluates the network anywhere), so the MPC cannot exploit an extrapolated
   force. The mu estimate itself follows the reference code (peak over ``|alpha| <= clip(seen,
   0.45, 0.6)`` rad, extrapolating where the data end).
4. *Safety filter*: the reference code has an optional CBF-style safeguard on the inputs; it is
   not part of the paper's comparison setting and is left out (all controllers here share the
   same NMPC with soft track-boundary constraints).
5. *Planner*: the reference uses its own constant-speed planner scaled by ``mu``; here all
   controllers share :class:`~llampc.planning.reference.Planner` (speed profile library at the
   estimated ``mu``), which is what makes the comparison about adaptation only.
6. *Kinematic phase*: the kinematic model is this package's 6-state kinematic bicycle (``vy``,
   ``omega`` relaxed to their kinematic values) with the nominal rolling resistance and drag.
7. *Switch*: the ELM NMPC starts cold at the switch (its first warm start is a forward
   simulation); the reference switches inside one NLP with a flag.
8. *Collection speed*: the paper starts both methods at ``mu = 1``. With ``mu = 1`` the
   kinematic NMPC of this package leaves the ETHZ track in the first hairpin (0.5 s in, stuck
   at 6 s: the kinematic model has no friction limit and the shared planner's speeds at
   ``mu = 1`` are near the limit). We use 0.6, chosen by a study of the collection ``mu`` on
   ETHZ (see benchmarks/README.md, "APACRace"); ``collect_mu`` (the reported ``mu_est`` is what
   the planner gets); ``collect_mu = 1`` restores the paper's setting.
9. *Steering-increment weight*: the baseline's two NMPCs keep the weight it was measured with,
   ``[apacrace] r_delta = 1`` (the other controllers race with ``[mpc] r_delta = 0.3``, tuned for
   the dynamic model in slow low-grip hairpins; with it this baseline spun on ETHZ exp. 1, see
   benchmarks/README.md, "Per-mu paths and r_delta 0.3 as the defaults"); ``r_delta = -1`` takes
   ``[mpc] r_delta``.

Diagnostics: ``model_index`` is -1 in the collection phase and 0 with the ELM model; timings
``bank`` = ELM update, ``window`` = parameter vector and mu estimate.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from ..adaptation.elm import ELMSettings, OnlineELM
from ..settings import from_mapping, in_range, positive, setting, validate
from ..vehicle import ORCA, ORCA_LIMITS, VehicleParams
from .controllers import MPCController, Observation, StepDiagnostics
from .models import PredictionModel
from .mpc import NMPC

__all__ = ["APACRaceSettings", "APACRaceController", "build_apacrace", "elm_prediction_model"]


@dataclass(frozen=True)
class APACRaceSettings:
    """Settings of the APACRace baseline (table ``[apacrace]``, the learner in ``[apacrace.elm]``)."""

    elm: ELMSettings = setting(ELMSettings(), "the ELM learner (see llampc.adaptation.elm)")
    substeps: int = setting(1, "RK4 sub-steps per Ts of both prediction models (as the other "
                            "controllers' NMPC)", check=positive)
    collect_mu: float = setting(0.6, "mu given to the planner during the collection phase (paper: "
                                "1.0; see the module docstring)", check=in_range(0.0, 5.0, lo_open=True))
    r_delta: float = setting(1.0, "steering-increment weight of both NMPCs [1/rad^2], in place of [mpc] "
                             "r_delta (-1: [mpc]'s; see the module docstring, difference 9)",
                             check=lambda v: None if v >= 0 or v == -1 else "must be >= 0 or -1")

    def __post_init__(self):
        validate(self)


def elm_prediction_model(learner: OnlineELM, substeps: int = 1) -> PredictionModel:
    """The NMPC model of an ELM learner: ``rhs(x, u, p)`` with the hidden layer embedded."""
    return PredictionModel.from_casadi("elm", learner.model.casadi_rhs, learner.n_p, substeps=substeps)


class APACRaceController(MPCController):
    """APACRace: kinematic NMPC while collecting data, then the NMPC with the online ELM model.

    Parameters
    ----------
    nmpc_kinematic: NMPC whose model is the kinematic bicycle (``n_p = 8``).
    nmpc_elm: NMPC whose model is :func:`elm_prediction_model` of ``learner``.
    planner: the shared reference planner (``reset()``, ``reference(x, mu)``).
    learner: the :class:`OnlineELM`.
    kinematic_theta: ``theta (8,)`` for the kinematic model (only ``Cr0, Cr2`` matter).
    collect_mu: friction estimate given to the planner during the collection phase.
    """

    name = "apacrace"

    def __init__(self, nmpc_kinematic, nmpc_elm, planner, learner: OnlineELM,
                 kinematic_theta=None, collect_mu: float = 0.6):
        super().__init__(nmpc_kinematic, planner)
        if nmpc_elm.n_p != learner.n_p:
            raise ValueError(f"nmpc_elm has n_p = {nmpc_elm.n_p}, the learner needs {learner.n_p}")
        self.nmpc_kinematic = nmpc_kinematic
        self.nmpc_elm = nmpc_elm
        self.learner = learner
        self.kinematic_theta = np.asarray(ORCA.theta if kinematic_theta is None else kinematic_theta, float)
        self.collect_mu = float(collect_mu)
        self._x_prev = None
        self.info = {"elm_n_hidden": learner.settings.n_hidden, "elm_window": learner.settings.window,
                     "collect_time_s": learner.settings.collect_time, "collect_mu": self.collect_mu}

    def nmpcs(self) -> list:
        return [self.nmpc_kinematic, self.nmpc_elm]

    @property
    def phase(self) -> str:
        """``"collect"`` (kinematic model) or ``"learned"`` (ELM model)."""
        return "collect" if self.learner.collecting else "learned"

    def reset(self, x0) -> None:
        self.planner.reset()
        self.nmpc_kinematic.reset()
        self.nmpc_elm.reset()
        self.nmpc = self.nmpc_kinematic
        self.learner.reset()
        self.failures = 0
        self._x_prev = None  # the first observation (x0) starts the first transition

    def adapt(self, obs: Observation, diag: StepDiagnostics):
        t0 = time.perf_counter()
        x = np.asarray(obs.x, float)
        ok = bool(np.all(np.isfinite(x)) and np.all(np.isfinite(obs.u_prev)))
        if ok and self._x_prev is not None:
            self.learner.update(self._x_prev, obs.u_prev, x)
        diag.sample_rejected = not ok
        self._x_prev = x if ok else None  # no two-step sample across a rejected observation
        t1 = time.perf_counter()
        if self.learner.collecting:
            self.nmpc = self.nmpc_kinematic  # MPCController.step solves with self.nmpc
            p, mu, index = self.kinematic_theta, self.collect_mu, -1
        else:
            self.nmpc = self.nmpc_elm
            p, mu, index = self.learner.params_vector(), self.learner.mu_estimate(), 0
        diag.timings["bank"] = t1 - t0
        diag.timings["window"] = time.perf_counter() - t1
        return p, mu, index


def build_apacrace(settings, tables, planner, mpc_settings, params: VehicleParams = ORCA,
                   limits=ORCA_LIMITS) -> APACRaceController:
    """The APACRace controller for race ``settings`` (``seed``, ``dt``) and NMPC ``mpc_settings``.

    ``tables.get("apacrace")`` may hold :class:`APACRaceSettings` keys and an ``elm`` sub-table;
    the ELM's ``seed`` and ``dt`` default to the race's.
    """
    table = dict((tables or {}).get("apacrace", {}))
    elm_table = dict(table.get("elm", {}))
    elm_table.setdefault("seed", int(settings.seed))
    elm_table.setdefault("dt", float(settings.dt))
    table["elm"] = elm_table
    a = from_mapping(APACRaceSettings, table, where="[apacrace]")
    learner = OnlineELM(a.elm, params)
    if a.r_delta >= 0:
        mpc_settings = dataclasses.replace(mpc_settings, r_delta=a.r_delta)
    kin = NMPC(mpc_settings, PredictionModel.from_structure("kinematic", params.fixed, a.substeps), limits)
    elm = NMPC(mpc_settings, elm_prediction_model(learner, a.substeps), limits)
    return APACRaceController(kin, elm, planner, learner, params.theta, a.collect_mu)
