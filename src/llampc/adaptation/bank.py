"""The model bank: ``N`` parameter sets (and model structures) as a struct of arrays.

A :class:`ModelBank` holds ``theta`` of shape ``(N, 8)`` (order :data:`llampc.vehicle.THETA_NAMES`),
one small integer per model indexing :attr:`ModelBank.structures` (names of
:data:`llampc.vehicle.MODELS`), and the fixed constants ``[lf, lr, m, Iz, Cm1, Cm2]``. Every
structure predicts the same 6-state ``[x, y, psi, vx, vy, omega]`` (paper, remark 2), so models of
different structures are compared by the same error.

:func:`sample_bank` draws ``theta`` uniformly and independently per parameter inside
:class:`BankBounds` (factors of the nominal ORCA values, or absolute values).

Default bounds (relative to ORCA), justified by ``benchmarks/study_lookback.py``: ``Df, Dr`` in
``[0.3, 1.3]`` x nominal -- the paper scenarios move them between 1.0 and ~0.5 x nominal, so the
truth keeps a margin of 0.2-0.3 to the edges of the bank -- and the other six parameters (nominal in
those scenarios) within ``+-10 %``. Wider bounds on those six gave larger friction errors (figures:
benchmarks/README.md): while the tyres are not saturated only the cornering stiffness ``B C D`` is
identifiable, so wide ``B, C`` bounds let a wrong ``D`` compensate. Widen with
:meth:`BankBounds.uniform` when ``B, C`` are really uncertain.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from ..errors import LlampcInputError
from ..settings import check_value, integer, one_of, setting, validate
from ..vehicle import (
    MODELS,
    NTHETA,
    ORCA,
    THETA_NAMES,
    VehicleParams,
    friction_coefficient,
)

MAX_BANK = 10**7
"""Largest bank :func:`sample_bank` accepts (memory is ``O(N)``: 64 bytes of ``theta`` per model)."""

PAPER_PRIOR = (0.1, 2.5)
"""The paper's honest prior: every parameter of ``theta`` uniform in this range x nominal (LLA-MPC "only
assumes some knowledge of [the parameters'] ranges", +-150 % around the actual values, kept positive)."""

PRIORS = {
    "default": {n: ((0.3, 1.3) if n in ("Df", "Dr") else (0.9, 1.1)) for n in THETA_NAMES},
    "paper": {n: PAPER_PRIOR for n in THETA_NAMES},
}
"""Named presets of :class:`BankBounds` (``prior``): relative bounds per parameter."""

_POSITIVE = ("Bf", "Br", "Cf", "Cr", "Df", "Dr")
"""Parameters that must stay > 0 for the physics to make sense (tyre stiffness, shape, peak force)."""


def _interval(v):
    """Settings check of one ``(lo, hi)`` pair."""
    if len(v) != 2:
        return "must be a pair (lo, hi)"
    lo, hi = v
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return "must be finite"
    if lo > hi:
        return "must have lo <= hi"
    if lo < 0:
        return "must be >= 0"
    return None


def _structures(v):
    """Settings check of ``structures`` (name -> fraction)."""
    if not isinstance(v, Mapping) or not v:
        return "must be a table of model structure -> fraction"
    bad = [k for k in v if k not in MODELS]
    if bad:
        return f"names unknown model structure(s) {', '.join(map(repr, bad))}; known: {', '.join(MODELS)}"
    w = list(v.values())
    if not all(isinstance(a, (int, float)) and np.isfinite(a) and a >= 0 for a in w) or sum(w) <= 0:
        return "must have fractions >= 0, not all 0"
    return None


def _bound(default, what):
    return setting(default, f"(lo, hi) of {what}: factors of nominal (mode 'relative') or absolute values",
                   check=_interval)


@dataclass(frozen=True)
class BankBounds:
    """Sampling box of the model bank: one ``(lo, hi)`` per parameter of ``theta``.

    ``mode="relative"``: factors of the nominal value (``nominal`` below, default ORCA);
    ``mode="absolute"``: values in the units of :class:`~llampc.vehicle.VehicleParams`.
    Validated: ``lo <= hi``, both finite and >= 0, and ``lo > 0`` for ``Bf, Br, Cf, Cr, Df, Dr``.
    A bound not given comes from the preset ``prior`` (:data:`PRIORS`; relative mode only):
    ``BankBounds(prior="paper")`` is the paper's honest prior, ``BankBounds(prior="paper", Df=(0.2, 2))``
    the same with ``Df`` set explicitly.
    """

    Bf: tuple[float, float] | None = _bound(None, "Bf [1/rad]")
    Br: tuple[float, float] | None = _bound(None, "Br [1/rad]")
    Cf: tuple[float, float] | None = _bound(None, "Cf [-]")
    Cr: tuple[float, float] | None = _bound(None, "Cr [-]")
    Df: tuple[float, float] | None = _bound(None, "Df [N]")
    Dr: tuple[float, float] | None = _bound(None, "Dr [N]")
    Cr0: tuple[float, float] | None = _bound(None, "Cr0 [N]")
    Cr2: tuple[float, float] | None = _bound(None, "Cr2 [N s^2/m^2]")
    mode: str = setting("relative", "'relative' (factors of nominal) or 'absolute'",
                        check=one_of("relative", "absolute"))
    prior: str = setting("default", "preset of the bounds not given explicitly: 'default' (Df, Dr [0.3, 1.3], the "
                         "other six [0.9, 1.1] x nominal) or 'paper' (all eight [0.1, 2.5] x nominal, the paper's "
                         "'ranges only' premise); a relative preset, so 'paper' needs mode 'relative' unless "
                         "all eight bounds are given", check=one_of(*PRIORS))
    structures: dict[str, float] = setting({"dynamic": 1.0}, "model structures of the bank and the fraction of "
                                           "the models of each (names of llampc.vehicle.MODELS: dynamic, "
                                           "kinematic, ellipse, stiffness); every structure reads the same bounds",
                                           check=_structures)

    def __post_init__(self):
        validate(self)
        missing = [n for n in THETA_NAMES if getattr(self, n) is None]
        if missing and self.mode != "relative":
            raise LlampcInputError(f"BankBounds: the presets are relative (factors of nominal): with mode "
                                   f"'absolute' give all eight bounds (missing: {', '.join(missing)})")
        for name in missing:  # the preset's bound (a relative one)
            object.__setattr__(self, name, PRIORS[self.prior][name])
        for name in THETA_NAMES:  # TOML gives lists; store tuples of floats
            v = getattr(self, name)
            try:
                object.__setattr__(self, name, tuple(float(a) for a in v))
            except (TypeError, ValueError):
                raise LlampcInputError(f"BankBounds.{name} = {v!r}: must be a pair of numbers (lo, hi)") from None
        validate(self)
        for name in _POSITIVE:
            if getattr(self, name)[0] <= 0:
                raise LlampcInputError(f"BankBounds.{name} = {getattr(self, name)!r}: lo must be > 0 "
                                       f"(a {name} of 0 has no physical meaning)")

    @classmethod
    def uniform(cls, tires: tuple[float, float] = (0.3, 1.3), others: float = 0.1) -> "BankBounds":
        """Relative bounds: ``Df, Dr`` in ``tires`` x nominal, the other six ``1 +- others``."""
        o = (1.0 - others, 1.0 + others)
        return cls(Df=tires, Dr=tires, **{n: o for n in THETA_NAMES if n not in ("Df", "Dr")})

    def box(self, nominal: VehicleParams = ORCA) -> tuple[np.ndarray, np.ndarray]:
        """``(lo (8,), hi (8,))`` in absolute units."""
        lo = np.array([getattr(self, n)[0] for n in THETA_NAMES])
        hi = np.array([getattr(self, n)[1] for n in THETA_NAMES])
        if self.mode == "relative":
            th = np.asarray(nominal.theta, float)
            lo, hi = lo * th, hi * th
        return lo, hi

    def contains(self, theta, nominal: VehicleParams = ORCA) -> np.ndarray:
        """Whether each parameter set of ``theta`` ``(..., 8)`` lies in the box (bool ``(...)``)."""
        lo, hi = self.box(nominal)
        theta = np.asarray(theta, float)
        return np.all((theta >= lo) & (theta <= hi), axis=-1)


@dataclass(frozen=True, eq=False)
class ModelBank:
    """``N`` models as a struct of arrays.

    Attributes
    ----------
    theta : (N, 8) float64, order :data:`~llampc.vehicle.THETA_NAMES`, read-only.
    structure : (N,) int8, index into ``structures`` for each model, read-only.
    structures : names of model structures (keys of :data:`llampc.vehicle.MODELS`).
    consts : (6,) float64 ``[lf, lr, m, Iz, Cm1, Cm2]`` shared by all models.
    """

    theta: np.ndarray
    structure: np.ndarray
    structures: tuple[str, ...] = ("dynamic",)
    consts: np.ndarray = None  # type: ignore[assignment]

    def __post_init__(self):
        theta = np.array(self.theta, dtype=np.float64, order="C", copy=True)
        if theta.ndim != 2 or theta.shape[1] != NTHETA or theta.shape[0] < 1:
            raise LlampcInputError(f"ModelBank.theta must have shape (N, {NTHETA}) with N >= 1, got {theta.shape}")
        if not np.all(np.isfinite(theta)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(theta), axis=1))[0])
            raise LlampcInputError(f"ModelBank.theta row {bad} is not finite")
        structures = tuple(self.structures)
        for s in structures:
            if s not in MODELS:
                raise LlampcInputError(f"ModelBank: unknown model structure {s!r}; known: {', '.join(MODELS)}")
        if len(structures) == 0 or len(structures) > 127:
            raise LlampcInputError("ModelBank.structures must name 1 to 127 model structures")
        st = np.asarray(self.structure)
        if st.shape == ():
            st = np.full(theta.shape[0], st)
        if st.shape != (theta.shape[0],) or (st.size and not np.issubdtype(st.dtype, np.integer)):
            raise LlampcInputError(f"ModelBank.structure must be {theta.shape[0]} integers, got shape {st.shape}")
        if st.min() < 0 or st.max() >= len(structures):
            raise LlampcInputError(f"ModelBank.structure must index structures (0..{len(structures) - 1})")
        st = st.astype(np.int8)
        consts = np.array(ORCA.fixed if self.consts is None else self.consts, dtype=np.float64)
        if consts.shape != (6,) or not np.all(np.isfinite(consts)) or np.any(consts[:5] <= 0):
            raise LlampcInputError(f"ModelBank.consts must be [lf, lr, m, Iz, Cm1, Cm2] (finite, lf..Cm1 > 0), "
                                   f"got {consts!r}")
        for a in (theta, st, consts):
            a.flags.writeable = False
        object.__setattr__(self, "theta", theta)
        object.__setattr__(self, "structure", st)
        object.__setattr__(self, "structures", structures)
        object.__setattr__(self, "consts", consts)

    def __len__(self) -> int:
        return self.theta.shape[0]

    @property
    def n(self) -> int:
        """Number of models ``N``."""
        return self.theta.shape[0]

    @functools.cached_property
    def mu(self) -> np.ndarray:
        """Friction coefficient ``(Df + Dr) / (m g)`` of every model, shape ``(N,)`` (read-only,
        computed once: the friction estimator reads it every step)."""
        mu = friction_coefficient(self.theta[:, 4], self.theta[:, 5], self.consts[2])
        mu.flags.writeable = False
        return mu

    def replace_rows(self, rows: np.ndarray, theta: np.ndarray) -> None:
        """Overwrite the parameter sets of models ``rows (m,)`` with ``theta (m, 8)`` in place (bank
        refinement, :mod:`llampc.adaptation.refine`); ``mu`` follows. The kernels keep their own copy:
        use :meth:`llampc.adaptation.LookBack.replace_models`, which updates both."""
        theta = np.asarray(theta, np.float64)
        rows = np.asarray(rows, np.int64)
        if theta.shape != (rows.size, NTHETA) or not np.all(np.isfinite(theta)):
            raise LlampcInputError(f"ModelBank.replace_rows needs finite theta of shape ({rows.size}, {NTHETA})")
        self.theta.flags.writeable = True
        try:
            self.theta[rows] = theta
        finally:
            self.theta.flags.writeable = False
        if "mu" in self.__dict__:
            mu = self.__dict__["mu"]
            mu.flags.writeable = True
            mu[rows] = friction_coefficient(theta[:, 4], theta[:, 5], self.consts[2])
            mu.flags.writeable = False

    def groups(self) -> list[tuple[str, np.ndarray]]:
        """``(structure name, indices (n_s,))`` for every structure present in the bank."""
        out = []
        for i, name in enumerate(self.structures):
            idx = np.flatnonzero(self.structure == i)
            if idx.size:
                out.append((name, idx))
        return out

    def params(self, j: int) -> VehicleParams:
        """The :class:`VehicleParams` of model ``j`` (constants from ``consts``)."""
        lf, lr, m, Iz, Cm1, Cm2 = self.consts
        return VehicleParams(lf=lf, lr=lr, m=m, Iz=Iz, Cm1=Cm1, Cm2=Cm2).with_theta(self.theta[int(j)])

    def structure_name(self, j: int) -> str:
        """Name of the model structure of model ``j``."""
        return self.structures[int(self.structure[int(j)])]


def _split_counts(n: int, structures) -> tuple[tuple[str, ...], np.ndarray]:
    if isinstance(structures, str):
        structures = (structures,)
    if isinstance(structures, Mapping):
        names = tuple(structures)
        w = np.array([float(structures[k]) for k in names])
        if np.any(~np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
            raise LlampcInputError(f"sample_bank: structure fractions must be >= 0 and not all 0, got {dict(structures)}")
    else:
        names = tuple(structures)
        w = np.ones(len(names))
    if not names:
        raise LlampcInputError("sample_bank: structures must name at least one model structure")
    counts = np.floor(n * w / w.sum()).astype(int)
    counts[np.argsort(-(n * w / w.sum() - counts), kind="stable")[: n - counts.sum()]] += 1
    return names, counts


def sample_bank(n: int, bounds: BankBounds | None = None, rng: np.random.Generator | None = None,
                structures: Sequence[str] | Mapping[str, float] | None = None, include=None,
                nominal: VehicleParams = ORCA) -> ModelBank:
    """A bank of ``n`` models with ``theta`` uniform in ``bounds`` (independently per parameter).

    Parameters
    ----------
    n : number of models, 1 <= n <= :data:`MAX_BANK`.
    bounds : sampling box (default :class:`BankBounds` ()).
    rng : the random generator (required: every random choice is explicit and seeded).
    structures : names of model structures, split as evenly as possible in contiguous blocks
        (``("dynamic", "kinematic")``), or a mapping name -> fraction (``{"dynamic": 0.9, "kinematic": 0.1}``);
        None: ``bounds.structures`` (default all ``"dynamic"``).
    include : optional ``(M, 8)`` parameter sets (absolute units) placed in the first ``M`` rows
        (the remaining ``n - M`` are sampled), e.g. the nominal model; ``M <= n``.
    nominal : the parameters that relative bounds and the constants refer to.
    """
    if not isinstance(rng, np.random.Generator):
        raise LlampcInputError("sample_bank: rng must be a numpy.random.Generator (e.g. np.random.default_rng(0))")
    check_value("sample_bank: n", n, integer(1, MAX_BANK))
    n = int(n)
    bounds = BankBounds() if bounds is None else bounds
    lo, hi = bounds.box(nominal)
    names, counts = _split_counts(n, bounds.structures if structures is None else structures)
    theta = rng.uniform(lo, hi, size=(n, NTHETA))
    if include is not None:
        inc = np.atleast_2d(np.asarray(include, float))
        if inc.ndim != 2 or inc.shape[1] != NTHETA or inc.shape[0] > n:
            raise LlampcInputError(f"sample_bank: include must have shape (M, 8) with M <= n={n}, got {inc.shape}")
        theta[: inc.shape[0]] = inc
    structure = np.repeat(np.arange(len(names), dtype=np.int8), counts)
    return ModelBank(theta, structure, names, nominal.fixed)
