"""`fracjoint montecarlo`: a sampled robustness study (linear verdict and compiled runs)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

from fracjoint.derive.errors import InputError, require

from ..core.scenario import load_scenario


def _cmd_montecarlo(args: argparse.Namespace) -> int:
    if args.samples < 1:
        raise InputError("--samples", "samples", "a number of samples >= 1", args.samples)
    if args.seed < 0:
        raise InputError("--seed", "seed", "a seed >= 0", args.seed)
    scenario = load_scenario(args.scenario, args.set)
    from ..analysis.montecarlo import Study, parse_distributions  # SciPy: after the cheap checks
    from ..studies.montecarlo import run_study, summary_table

    dists = parse_distributions({"uniform": args.uniform, "normal": args.normal,
                                 "lognormal": args.lognormal})
    study = Study(scenario, dists, args.seed, args.linear_only)
    study.sample(0)  # the first sample's scenario: keys and values checked before anything
    require("pyarrow", "dask")  # samples.parquet
    say = (lambda text: print(f"fracjoint montecarlo: {text}", file=sys.stderr)) \
        if sys.stderr.isatty() else None
    summary = run_study(study, args.samples, Path(args.out), args.resume, args.scheduler,
                        args.workers, say=say)
    if args.json:
        print(json.dumps(summary))
    else:
        print(summary_table(summary), end="")
        print(f"\nwrote samples.parquet, summary.json and {len(summary['figures'])} figures to "
              f"{args.out} ({summary['computed']} samples computed, {summary['resumed']} "
              f"resumed) in {summary['wall_s']:.1f} s")
    return 0


def add_montecarlo(sub: argparse._SubParsersAction, scenario_options) -> Callable:
    p = sub.add_parser("montecarlo",
                       description="Draw scenario keys from distributions and, for every "
                       "sample, record the linear verdict (MIMO argument principle, smallest "
                       "phase margin) and the compiled nonlinear run's e_max, e_rms, u_max and "
                       "divergence. Writes samples.parquet (as results arrive; --resume "
                       "computes only what is missing), summary.json (Clopper-Pearson 95% "
                       "intervals, quantiles, agreement) and figures. Needs the [dask] extra "
                       "(pyarrow).")
    scenario_options(p, backend=False)
    p.add_argument("--samples", type=int, required=True, metavar="N", help="number of samples")
    for kind, spec, text in (("uniform", "LO:HI", "uniform on [LO, HI]"),
                             ("normal", "MEAN:SD", "normal"),
                             ("lognormal", "MEDIAN:SIGMA", "MEDIAN * exp(SIGMA z)")):
        p.add_argument(f"--{kind}", action="append", default=[], metavar=f"KEY={spec}",
                       help=f"a {text} distribution (repeatable; + joins keys that take the "
                       "same value)")
    p.add_argument("--seed", type=int, default=0, help="the study's seed (default 0); sample "
                   "i has its own seed from it")
    p.add_argument("--linear-only", action="store_true",
                   help="linear verdicts only, no simulations")
    p.add_argument("--resume", action="store_true",
                   help="continue the study in --out: compute only the missing samples")
    p.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler tcp://HOST:PORT "
                   "(default: $FRACJOINT_SCHEDULER, else local processes)")
    p.add_argument("--workers", type=int, default=None,
                   help="local processes (default: cores)")
    p.add_argument("--out", default="out/montecarlo", metavar="DIR",
                   help="output folder (default out/montecarlo)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    return _cmd_montecarlo
