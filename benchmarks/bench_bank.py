"""Per-step time of the bank kernels, side by side in one run (median and p99 per N).

One "step" = one RK4 step of the dynamic bicycle for all N models + weighted error
(``kernel.step``); the ``lookback`` column adds the window bookkeeping and the argmin
(``LookBack.update`` on the auto backend). Backends are timed round-robin (one step of each in
turn) so load changes on a shared machine hit all columns alike; compare ratios, not absolute ms.

    python benchmarks/bench_bank.py [--sizes 1000 10000 20000 100000 1000000] [--budget 1.5]
                                    [--isa]     # also time a build without the AVX2 clone
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import sysconfig
import tempfile
import time
from pathlib import Path

import numpy as np

from llampc.adaptation import LookBack, c_available, c_build_info, make_kernel, sample_bank
from llampc.adaptation.kernels import CKernel
from llampc.vehicle import ORCA, get_model, rk4

SRC = Path(__file__).resolve().parents[1] / "src/llampc/adaptation/kernels/_bank_c.c"


def baseline_module():
    """The C kernel compiled without target_clones (SSE2 baseline only), or None."""
    tmp = Path(tempfile.mkdtemp())
    so = tmp / ("_bank_c" + sysconfig.get_config_var("EXT_SUFFIX"))
    cmd = ["gcc", "-O3", "-ffast-math", "-fopenmp", "-fPIC", "-shared", "-DBANK_NO_CLONES",
           f"-I{sysconfig.get_paths()['include']}", str(SRC), "-o", str(so), "-lm"]
    if subprocess.run(cmd, capture_output=True).returncode != 0:
        return None
    spec = importlib.util.spec_from_file_location("_bank_c", so)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class BaselineCKernel(CKernel):
    def __init__(self, mod, *a, **kw):
        super().__init__(*a, **kw)
        self._mod = mod
        self.name = "c-sse2"

    def errors(self, x_prev, u_prev, dobs, dt, out):
        self._mod.step_dynamic(self._soa, self.n, self._consts, tuple(float(v) for v in x_prev[2:]),
                               (float(u_prev[0]), float(u_prev[1])), tuple(float(v) for v in dobs), self._w,
                               dt, self.substeps, self.threads, out)


def samples(k):
    f = get_model("dynamic").numpy
    x = np.array([1.0, 2.0, 0.4, 2.0, 0.1, 1.0])
    out = []
    for i in range(k):
        u = np.array([0.6, 0.25 * np.sin(0.3 * i)])
        xn = rk4(f, x, u, ORCA.theta, ORCA.fixed, 0.02, 10)
        out.append((x, u, xn))
        x = xn
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 20000, 100000, 1000000])
    ap.add_argument("--budget", type=float, default=1.5, help="seconds of timing per N")
    ap.add_argument("--isa", action="store_true", help="also time the C kernel built without the AVX2 clone")
    ap.add_argument("--no-numpy64", action="store_true")
    a = ap.parse_args(argv)
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, {os.cpu_count()} CPUs, C kernel: "
          f"{c_build_info() if c_available() else 'not built'}")
    base = baseline_module() if (a.isa and c_available()) else None
    data = samples(64)
    rows = []
    for n in a.sizes:
        bank = sample_bank(n, None, np.random.default_rng(0))
        cols = {}
        if not a.no_numpy64:
            cols["numpy64"] = make_kernel(bank, backend="numpy64")
        cols["numpy32"] = make_kernel(bank, backend="numpy32")
        if c_available():
            cols["c 1thr"] = make_kernel(bank, backend="c", threads=1)
            cols["c 2thr"] = make_kernel(bank, backend="c", threads=2)
            if base is not None:
                cols["c sse2 2thr"] = BaselineCKernel(base, bank.theta, "dynamic", bank.consts, np.ones(6), 1, 2)
        looks = {"lookback": LookBack(bank, window=10)}
        if c_available():
            looks["lookback 1thr"] = LookBack(bank, window=10, threads=1)
        look = looks["lookback"]
        outs = {k: np.empty(n, v.dtype) for k, v in cols.items()}
        times = {k: [] for k in list(cols) + list(looks)}
        t_start, i = time.perf_counter(), 0
        while True:
            s = data[i % len(data)]
            for k, kern in cols.items():
                t = time.perf_counter()
                kern.step(*s, 0.02, out=outs[k])
                times[k].append(time.perf_counter() - t)
            for k, lb in looks.items():
                t = time.perf_counter()
                lb.update(*s)
                times[k].append(time.perf_counter() - t)
            i += 1
            if i >= 3 and (time.perf_counter() - t_start > a.budget or i >= 2000):
                break
        rows.append((n, i, {k: (np.median(v[1:]) * 1e3, np.percentile(v[1:], 99) * 1e3) for k, v in times.items()}))
        print(f"  N={n}: {i} steps each", file=sys.stderr)
    names = list(rows[0][2])
    print(f"\nper-step time [ms], median / p99 (lookback = LookBack.update on '{look.backend_name}')")
    print(f"{'N':>8s} {'steps':>5s} " + " ".join(f"{k:>17s}" for k in names))
    for n, i, r in rows:
        print(f"{n:8d} {i:5d} " + " ".join(f"{r[k][0]:8.3f}/{r[k][1]:8.3f}" for k in names))
    if "c 2thr" in names:
        print("\nratios of medians vs 'c 2thr': " + "; ".join(
            f"N={n}: " + ", ".join(f"{k} {r[k][0] / r['c 2thr'][0]:.2f}x" for k in names if k != "c 2thr")
            for n, _, r in rows))


if __name__ == "__main__":
    main()
