"""Fit the float32 polynomial approximations hard-coded in ``src/llampc/adaptation/kernels/_bank_c.c``.

Each function is ``x * P(x^2)`` (odd) or ``P(x^2)`` (even) on a reduced interval; the coefficients
minimise the maximum error on a dense grid (Lawson's iteratively reweighted least squares, started
from the least-squares fit), relative for atan and sin on [0, pi/2] ... see FUNCS. The script prints
the coefficients as C float literals and the max error of a float32 Horner evaluation (with fma,
as the compiler emits on AVX2/AVX-512) against float64 numpy:

    python benchmarks/fit_kernel_poly.py
"""

from __future__ import annotations

import numpy as np

# name: (f, interval [0, b], parity, number of coefficients, error kind)
FUNCS = {
    "atan [0,1]": (np.arctan, 1.0, "odd", 9, "rel"),
    "sin [0,pi/2]": (np.sin, np.pi / 2, "odd", 6, "abs"),
}


def fit(f, b, parity, ncoef, kind, iters=60, npts=20000):
    x = np.linspace(0.0, b, npts)[1:] if parity == "odd" else np.linspace(0.0, b, npts)
    t = x * x
    y = f(x)
    if parity == "odd":
        basis = np.stack([x * t**i for i in range(ncoef)], axis=1)
    else:
        basis = np.stack([t**i for i in range(ncoef)], axis=1)
    scale = np.abs(y) if kind == "rel" else np.ones_like(y)
    A = basis / scale[:, None]
    r = y / scale
    w = np.ones_like(x) / x.size
    for _ in range(iters):  # Lawson: weights grow where the error is large -> minimax
        sw = np.sqrt(w)
        c, *_ = np.linalg.lstsq(A * sw[:, None], r * sw, rcond=None)
        err = np.abs(A @ c - r)
        w = w * err
        w /= w.sum()
    return c


def horner32(c, x, parity):
    x = np.asarray(x, np.float32)
    t = (x * x).astype(np.float32)
    c32 = np.asarray(c, np.float32)
    p = np.full_like(x, c32[-1])
    for ci in c32[-2::-1]:
        p = (np.float64(p) * t + ci).astype(np.float32)  # fma: one rounding
    return (x * p).astype(np.float32) if parity == "odd" else p


def main():
    for name, (f, b, parity, ncoef, kind) in FUNCS.items():
        c = fit(f, b, parity, ncoef, kind)
        x = np.linspace(0.0, b, 2_000_001)[1:].astype(np.float32)
        ref = f(x.astype(np.float64))
        got = horner32(c, x, parity).astype(np.float64)
        err = np.abs(got - ref) / (np.abs(ref) if kind == "rel" else 1.0)
        print(f"{name}: {ncoef} coefficients, max {kind} error (float32 Horner) {err.max():.3g}")
        print("   {" + ", ".join(f"{np.float32(v)!r}f".replace("np.float32(", "").replace(")", "")
                           for v in c) + "}")


if __name__ == "__main__":
    main()
