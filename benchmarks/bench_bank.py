"""Per-step time of the bank kernels, side by side in one run (median and p99 per N).

One "step" = one RK4 step of the dynamic bicycle for all N models + weighted error
(``kernel.step``); the ``lookback`` column adds the window bookkeeping and the argmin
(``LookBack.update`` on the auto backend). Backends are timed round-robin (one step of each in
turn) so load changes on a shared machine hit all columns alike; compare ratios, not absolute ms.

    python benchmarks/bench_bank.py [--sizes 1000 10000 20000 100000 1000000] [--budget 1.5]
                                    [--isa]     # also time a build without the AVX2 clone
    python benchmarks/bench_bank.py --ab REV [--sizes 20000 100000 1000000] [--budget 3]
        # LookBack.update with the C kernel of git revision REV vs the working tree, 1 and 2
        # threads, hot loop and with ~300 KB of numpy work between steps (cold caches), interleaved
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

from llampc.adaptation import (
    LookBack,
    c_available,
    c_build_info,
    make_kernel,
    sample_bank,
)
from llampc.adaptation.kernels import CKernel
from llampc.vehicle import ORCA, get_model, rk4

SRC = Path(__file__).resolve().parents[1] / "src/llampc/adaptation/kernels/_bank_c.c"


def baseline_module():
    """The C kernel compiled without target_clones (SSE2 baseline only), or None."""
    try:
        return build_module(SRC.read_text(), "_bank_c_sse2", ("-DBANK_NO_CLONES",))
    except subprocess.CalledProcessError:
        return None


def build_module(src_text: str, name: str, extra=()):
    """Compile C source text into a temporary extension module (setup.py's flags) and import it."""
    tmp = Path(tempfile.mkdtemp())
    c = tmp / f"{name}.c"
    c.write_text(src_text.replace("PyInit__bank_c", f"PyInit_{name}").replace('"_bank_c"', f'"{name}"'))
    so = tmp / (name + sysconfig.get_config_var("EXT_SUFFIX"))
    cmd = ["gcc", "-O3", "-ffast-math", "-fno-strict-aliasing", "-std=c99", "-fopenmp", "-fPIC", "-shared",
           *extra, f"-I{sysconfig.get_paths()['include']}", str(c), "-o", str(so), "-lm"]
    subprocess.run(cmd, check=True)
    spec = importlib.util.spec_from_file_location(name, so)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def ab_lookback(rev: str, sizes, budget: float, junk_kb: int = 300):
    """LookBack.update, kernel of `rev` vs the working tree, side by side (see the module docstring)."""
    old_src = subprocess.run(["git", "show", f"{rev}:src/llampc/adaptation/kernels/_bank_c.c"], check=True,
                             capture_output=True, text=True, cwd=SRC.parents[4]).stdout
    mods = {"old": build_module(old_src, "_bank_c_old"), "new": build_module(SRC.read_text(), "_bank_c_new")}
    data = samples(64)
    junk = np.random.default_rng(1).standard_normal(max(1, junk_kb * 128))  # junk_kb KB of float64
    print(f"LookBack.update [ms] median (p90), old = {rev}, new = working tree; 'cold' = {junk_kb} KB numpy work between steps")
    for n in sizes:
        bank = sample_bank(n, None, np.random.default_rng(0))
        looks = {}
        for thr in (1, 2):
            for tag, mod in mods.items():
                lb = LookBack(bank, window=10, threads=thr)
                lb._fused._mod = mod
                looks[(tag, thr)] = lb
        times = {(k, cold): [] for k in looks for cold in (0, 1)}
        t0, i = time.perf_counter(), 0
        while True:
            s = data[i % len(data)]
            for cold in (0, 1):
                for k, lb in looks.items():
                    if cold:
                        junk[:] = junk[::-1].copy()  # reads and writes all of it, stays bounded
                        junk *= -1.0
                    else:
                        lb.update(*s)  # warm the same loop once
                    t = time.perf_counter()
                    lb.update(*s)
                    times[(k, cold)].append(time.perf_counter() - t)
            i += 1
            if i >= 5 and (time.perf_counter() - t0 > budget or i >= 3000):
                break
        line = []
        for cold in (0, 1):
            for thr in (1, 2):
                o = np.array(times[(("old", thr), cold)][2:]) * 1e3
                nw = np.array(times[(("new", thr), cold)][2:]) * 1e3
                line.append(f"{'cold' if cold else 'hot '} {thr}thr old {np.median(o):.3f} ({np.percentile(o, 90):.3f}) "
                            f"new {np.median(nw):.3f} ({np.percentile(nw, 90):.3f}) ratio {np.median(o) / np.median(nw):.2f}x")
        print(f"N={n} ({i} rounds):\n  " + "\n  ".join(line))


class BaselineCKernel(CKernel):
    def __init__(self, mod, *a, **kw):
        super().__init__(*a, **kw)
        self._mod = mod  # CKernel calls the compiled module through _mod
        self.name = "c-sse2"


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
    ap.add_argument("--ab", metavar="REV", help="A/B of LookBack.update: C kernel at git REV vs working tree")
    ap.add_argument("--junk-kb", type=int, default=300, help="--ab: KB of numpy work between 'cold' steps")
    a = ap.parse_args(argv)
    if a.ab:
        ab_lookback(a.ab, a.sizes, a.budget, a.junk_kb)
        return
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
