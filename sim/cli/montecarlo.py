"""`fracjoint montecarlo`: a sampled robustness study (linear verdict and compiled runs)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

from fracjoint.derive.errors import InputError, require

from ..core.scenario import load_scenario
from .syntax import parse_distributions

RARE_SAMPLES = 1000  # --rare: samples per level of the subset simulation (default)
SOBOL_METHODS = ("saltelli", "pce")  # --sobol-method, the default first
PCE_RATIO = 3  # --sobol-method pce: runs per term of the chaos (analysis.uq.PCE_RATIO)


def _say() -> Callable[[str], None] | None:
    return (lambda text: print(f"fracjoint montecarlo: {text}", file=sys.stderr)) \
        if sys.stderr.isatty() else None


def _mode(args: argparse.Namespace) -> str:
    """plain, sobol, rare or robustness; flags of another mode are bad input."""
    modes = [m for m, on in (("sobol", args.sobol is not None), ("rare", args.rare is not None),
                             ("robustness", args.epsilon is not None or args.delta is not None))
             if on]
    if len(modes) > 1:
        raise InputError("command line", "--" + modes[1].replace("robustness", "epsilon"),
                         "one of --sobol, --rare and --epsilon/--delta at a time")
    mode = modes[0] if modes else "plain"
    if mode != "plain":
        for flag, on in (("--resume", args.resume), ("--linear-only", args.linear_only)):
            if on:
                raise InputError("command line", flag, "a plain study (not with --" +
                                 mode.replace("robustness", "epsilon") + ")")
    if args.event is not None and mode != "robustness":
        raise InputError("command line", "--event", "--epsilon/--delta as well")
    if mode == "plain" and args.samples is None:
        raise InputError("command line", "--samples", "a number of samples (or --sobol N, "
                         "--rare EVENT, --epsilon E --delta D)")
    if args.samples is not None and args.samples < 1:
        raise InputError("--samples", "samples", "a number of samples >= 1", args.samples)
    if args.sobol_method is not None and mode != "sobol":
        raise InputError("command line", "--sobol-method", "--sobol N as well")
    if args.sobol_method not in (None, *SOBOL_METHODS):
        raise InputError("--sobol-method", "method", " or ".join(SOBOL_METHODS),
                         args.sobol_method)
    if mode == "sobol" and args.sobol_method == "pce":
        keys = len(args.uniform) + len(args.normal) + len(args.lognormal)
        if args.sobol < PCE_RATIO * (keys + 1):
            raise InputError("--sobol", "N", f"at least {PCE_RATIO} x (keys + 1) = "
                             f"{PCE_RATIO * (keys + 1)} runs with --sobol-method pce",
                             args.sobol)
    elif mode == "sobol" and (args.sobol < 2 or args.sobol & (args.sobol - 1)):
        raise InputError("--sobol", "N", "a power of two >= 2 (Saltelli's design)", args.sobol)
    if mode == "sobol" and args.samples is not None:
        raise InputError("command line", "--samples", "no --samples with --sobol (it runs "
                         "N x (keys + 2) points, or N with --sobol-method pce)")
    if mode == "robustness":
        if args.delta is None or not 0 < args.delta < 1:
            raise InputError("--delta", "delta", "a confidence level 0 < delta < 1", args.delta)
        if (args.epsilon is None) == (args.samples is None):
            raise InputError("command line", "--epsilon", "either --epsilon E (N = "
                             "ceil(ln(1/delta)/E) samples) or --samples N, not both")
        if args.epsilon is not None and not 0 < args.epsilon < 1:
            raise InputError("--epsilon", "epsilon", "a probability 0 < epsilon < 1",
                             args.epsilon)
    return mode


def _cmd_montecarlo(args: argparse.Namespace) -> int:
    if args.seed < 0:
        raise InputError("--seed", "seed", "a seed >= 0", args.seed)
    mode = _mode(args)
    scenario = load_scenario(args.scenario, args.set)
    from ..analysis.montecarlo import Study  # SciPy: after the cheap checks

    dists = parse_distributions({"uniform": args.uniform, "normal": args.normal,
                                 "lognormal": args.lognormal})
    study = Study(scenario, dists, args.seed, args.linear_only)
    try:
        return _run(mode, args, study)
    except InputError as exc:  # a sample the scenario rejects: say which flags drew it
        if exc.source is None or not exc.source.startswith("sample "):
            raise
        kinds = "/".join(sorted({f"--{d.kind}" for d in dists}))
        raise InputError(f"{kinds} ({exc.source})", exc.key, exc.expected, exc.got) from None


def _run(mode: str, args: argparse.Namespace, study) -> int:
    """The study of ``mode`` on the built ``study``; its output."""
    study.sample(0)  # the first sample's scenario: keys and values checked before anything
    if mode != "plain":
        return _cmd_uq(mode, args, study)
    from ..studies.montecarlo import run_study, summary_table  # deferred: matplotlib, SciPy

    require("pyarrow", "dask")  # samples.parquet
    summary = run_study(study, args.samples, Path(args.out), args.resume, args.scheduler,
                        args.workers, say=_say())
    if args.json:
        print(json.dumps(summary))
    else:
        print(summary_table(summary), end="")
        print(f"\nwrote samples.parquet, summary.json and {len(summary['figures'])} figures to "
              f"{args.out} ({summary['computed']} samples computed, {summary['resumed']} "
              f"resumed) in {summary['wall_s']:.1f} s")
    return 0


def _cmd_uq(mode: str, args: argparse.Namespace, study) -> int:
    """--sobol, --rare and --epsilon/--delta (SALib only for --sobol)."""
    from ..analysis import uq  # deferred (as every command's modules): CasADi, SciPy
    from ..studies import uq as studies

    run = {"scheduler": args.scheduler, "workers": args.workers, "say": _say()}
    out = Path(args.out)
    if mode == "sobol":
        method = args.sobol_method or "saltelli"
        if method == "saltelli":
            require("SALib", "uq")
        report = studies.sobol_study(study.scenario, study.distributions, args.sobol,
                                     args.seed, out, method, **run)
        text = studies.sobol_text(report) + (f"\nwrote sobol.json and sobol.png to {out} "
                                             f"({report['samples']} runs) in "
                                             f"{report['wall_s']:.1f} s")
        code = 0
    elif mode == "rare":
        event = uq.parse_event(args.rare, "--rare", continuous=True)
        report = studies.rare_study(study.scenario, study.distributions, event,
                                    args.samples or RARE_SAMPLES, args.seed, out, **run)
        point = report["design_point"]
        text = (f"P({report['event']}) = {report['estimate']:.4g} (coefficient of variation "
                f"{report['cov']:.3g}) from {report['runs']} runs, {report['method']}\n"
                + (f"most probable failure found: {point}, written as "
                   f"{out / report['scenario_file']}" if point else "no failure found")
                + f"\nwrote rare.json to {out}")
        code = 0
    else:
        event = uq.parse_event(args.event or "unstable", "--event")
        samples = args.samples or uq.robustness_samples(args.epsilon, args.delta)
        report = studies.robustness_study(study, event, samples, args.delta, out, **run)
        text = report["statement"] + f"\nwrote robustness.json to {out}"
        code = 0 if report["passed"] else 1
    if args.json:
        print(json.dumps(report))
    else:
        print(text)
    return code


def add_montecarlo(sub: argparse._SubParsersAction, scenario_options) -> Callable:
    p = sub.add_parser("montecarlo",
                       description="Draw scenario keys from distributions and, for every "
                       "sample, record the linear verdict (MIMO argument principle, smallest "
                       "phase margin) and the compiled nonlinear run's e_max, e_rms, u_max and "
                       "divergence. Writes samples.parquet (as results arrive; --resume "
                       "computes only what is missing), summary.json (Clopper-Pearson 95% "
                       "intervals, quantiles, agreement) and figures. Needs the [dask] extra "
                       "(pyarrow). Instead of this plain study: --sobol (global "
                       "sensitivity), --rare (a small failure probability) or --epsilon/"
                       "--delta (the randomised-robustness statement), over the same "
                       "distributions.")
    scenario_options(p, backend=False)
    p.add_argument("--samples", type=int, metavar="N", help="number of samples (--rare: per "
                   f"level, default {RARE_SAMPLES}; with --delta: the samples to check)")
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
    p.add_argument("--sobol", type=int, metavar="N", help="Sobol first-order and total "
                   "indices of e_max, e_rms, i_max, u_max and the coupled margins over the "
                   "sampled keys: Saltelli's design of N x (keys + 2) runs (N a power of "
                   "two; needs [uq]), or with --sobol-method pce a polynomial chaos fitted "
                   "to N runs; bootstrap 95%% intervals; sobol.json, sobol.png")
    p.add_argument("--sobol-method", metavar="METHOD", help="the estimator of --sobol: "
                   "saltelli (default: no model assumption) or pce (a least-squares "
                   "polynomial chaos of N >= 3 x (keys + 1) runs, its Q2 per output; far "
                   "fewer runs for smooth outputs)")
    p.add_argument("--rare", metavar="EVENT", help="P(EVENT) by subset simulation, EVENT "
                   "OUTPUT>VALUE or OUTPUT<VALUE (e_max>0.3, disk_margin<0.1): estimate, "
                   "coefficient of variation, runs, the most probable failure point as a "
                   "scenario file; rare.json")
    p.add_argument("--epsilon", type=float, metavar="E", help="randomised robustness: run "
                   "N = ceil(ln(1/D)/E) samples; no --event in any proves P(event) <= E with "
                   "confidence 1 - D (exit 1 when one fails); robustness.json")
    p.add_argument("--delta", type=float, metavar="D", help="the confidence 1 - D of "
                   "--epsilon (or of --samples N: then the E that N proves)")
    p.add_argument("--event", metavar="EVENT", help="the failure --epsilon counts: "
                   "OUTPUT>VALUE, OUTPUT<VALUE, unstable (the coupled digital loop; default) "
                   "or diverged")
    p.add_argument("--out", default="out/montecarlo", metavar="DIR",
                   help="output folder (default out/montecarlo)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    return _cmd_montecarlo
