"""``llampc bench``: per-step controller time (median, p99, max, by phase), setup time and peak
memory of several configurations, measured side by side in one run (see
:mod:`llampc.experiments.bench`)."""

from __future__ import annotations

import json
import sys

from ..errors import LlampcInputError


def _mpc_option(text: str) -> tuple[str, object]:
    if "=" not in text:
        raise LlampcInputError(f"--mpc {text!r}: expected KEY=VALUE (e.g. solver=sqp)")
    from ..experiments.bench import parse_value

    key, val = text.split("=", 1)
    return key.strip(), parse_value(val)


def register(sub) -> None:
    p = sub.add_parser("bench", help="time the controllers side by side (step time by phase, setup, memory)",
                       description="Per-step controller time of LLA-MPC at several bank sizes and of the "
                                   "baselines, interleaved in one closed-loop run, plus setup time and "
                                   "peak memory (one subprocess per configuration).")
    p.add_argument("--configs", nargs="+", metavar="CONFIG",
                   help="configurations: lla-<N> (e.g. lla-2e4), oracle, nominal, apacrace "
                        "(default: lla-1e3 lla-1e4 lla-2e4 lla-1e5 lla-1e6 oracle nominal apacrace); "
                        "a suffix /key=value,... sets [mpc] settings of that configuration only, e.g. "
                        "oracle/hpipm_warm_start=false (HPIPM started cold); a key "
                        "lookback.KEY sets the [lookback] setting KEY instead, e.g. "
                        "lla-2e4/lookback.prepare_ahead=false (no look-back preparation phase); "
                        "hifi-lla-<N>, hifi-oracle, hifi-nominal: the high-fidelity race (the full-size car on "
                        "the multibody plant, optional extra highfidelity), with its work per step against "
                        "the 20 ms period")
    p.add_argument("--steps", type=int, help="timed steps (default 300; --quick: 20)")
    p.add_argument("--warmup", type=int, help="untimed steps first (default 50; --quick: 5)")
    p.add_argument("--quick", action="store_true", help="small run: lla-100 and oracle, 20 steps, no memory probe")
    p.add_argument("--track", help="track name or CSV (default: shared/tracks/ethz.csv if present, "
                                   "else the default built-in track; hifi- configurations: "
                                   "shared/tracks/tum/Norisring.csv)")
    p.add_argument("--scenario", help="friction scenario (default paper-exp2; hifi- configurations: linear-decay)")
    p.add_argument("--seed", type=int, default=0, help="seed of the bank sampling (default 0)")
    p.add_argument("--bank-backend", dest="bank_backend", default="auto", choices=["auto", "c", "numpy32", "numpy64"],
                   help="bank kernel backend (default auto: the C kernel if compiled, else numpy32)")
    p.add_argument("--mpc", action="append", default=[], metavar="KEY=VALUE",
                   help="[mpc] setting for every configuration (repeatable), e.g. --mpc solver=sqp")
    p.add_argument("--no-memory", dest="memory", action="store_false", help="skip the per-configuration "
                                                                             "memory subprocesses")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..experiments.bench import (
        DEFAULT_CONFIGS,
        QUICK_CONFIGS,
        format_table,
        run_bench,
    )

    configs = args.configs or (QUICK_CONFIGS if args.quick else DEFAULT_CONFIGS)
    steps = args.steps if args.steps is not None else (20 if args.quick else 300)
    warmup = args.warmup if args.warmup is not None else (5 if args.quick else 50)
    memory = args.memory and not args.quick
    mpc = dict(_mpc_option(t) for t in args.mpc)

    def progress(msg):
        if sys.stderr.isatty():
            sys.stderr.write(f"\r  {msg:60s}")
            sys.stderr.flush()

    report = run_bench(configs, steps=steps, warmup=warmup, track=args.track, scenario=args.scenario,
                       seed=args.seed, mpc=mpc, bank_backend=args.bank_backend, memory=memory,
                       progress=progress)
    if sys.stderr.isatty():
        sys.stderr.write("\n")
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(format_table(report))
    return 0
