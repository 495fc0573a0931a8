"""`fracjoint experiment` (an identification log from the plant) and `fracjoint identify`."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path

from fracjoint.derive.errors import InputError


def _pairs(texts: list[str], flag: str) -> dict[str, float]:
    out = {}
    for text in texts:
        key, sep, value = text.partition("=")
        try:
            out[key.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise InputError("command line", flag, "KEY=VALUE with a number", text)
    return out


EXPERIMENT_FLAGS = {"excitation": "--excitation", "amplitude": "--amplitude",
                    "T, dt": "--T/--dt", "noise": "--noise", "measure": "--measure"}


def _cmd_experiment(args: argparse.Namespace) -> int:
    # deferred: these load CasADi (fracjoint --help stays fast)
    from fracjoint.derive.model import load_model

    from ..analysis.experiment import DEFAULT_NOISE, Experiment, run_experiment
    from ..core.io import write_csv

    model = load_model(args.model)
    exp = Experiment(args.excitation, args.amplitude, args.T, args.dt,
                     tuple(s.strip() for s in args.measure.split(",") if s.strip()),
                     DEFAULT_NOISE | _pairs(args.noise, "--noise"), args.seed)
    try:
        columns = run_experiment(exp, model)
    except InputError as exc:  # the experiment's fields are these flags
        if exc.source != "experiment":
            raise
        raise InputError("command line", EXPERIMENT_FLAGS.get(exc.key, exc.key), exc.expected,
                         exc.got) from None
    write_csv(Path(args.out), columns)
    print(f"wrote {args.out}: {len(columns['t'])} rows, columns {', '.join(columns)}")
    return 0


def add_experiment(sub: argparse._SubParsersAction, scenario_options) -> Callable:
    # deferred: these load CasADi (fracjoint --help stays fast)
    from ..analysis.experiment import DEFAULT_NOISE, EXCITATIONS

    p = sub.add_parser("experiment", description="Simulate an open-loop voltage excitation of "
                       "every joint on the plant (RK4, each row's voltage held; a planar arm "
                       "starts hanging at rest) and write a log for `fracjoint identify`, "
                       "with result.csv's column names and measurement noise.")
    p.add_argument("--model", metavar="FILE", help="model TOML (default: the paper's robot)")
    p.add_argument("--excitation", choices=EXCITATIONS, default="chirp",
                   help="chirp (log sweep 0.2-50 Hz), prbs (5 ms hold) or multisine "
                   "(default %(default)s)")
    p.add_argument("--amplitude", type=float, default=0.0, metavar="V",
                   help="peak voltage, at most v_max (default: 10%% of the smallest v_max)")
    p.add_argument("--T", type=float, default=10.0, metavar="S", help="duration (default 10 s)")
    p.add_argument("--dt", type=float, default=1e-3, metavar="S",
                   help="row period and RK4 step (default 1e-3 s)")
    p.add_argument("--measure", default="q,theta,i", metavar="SIGNALS",
                   help="measured signals among q, qdot, theta, thetadot, i (default %(default)s)")
    p.add_argument("--noise", action="append", default=[], metavar="SIGNAL=SD",
                   help="measurement noise SD (repeatable; default "
                   + ", ".join(f"{k}={v:g}" for k, v in DEFAULT_NOISE.items()) + ")")
    p.add_argument("--seed", type=int, default=0, help="random seed (prbs, multisine, noise)")
    p.add_argument("--out", required=True, metavar="LOG.csv", help="the log file to write")
    return _cmd_experiment


def _cmd_identify(args: argparse.Namespace) -> int:
    # deferred: these load CasADi (fracjoint --help stays fast)
    from fracjoint.derive.model import load_model, model_from_dict

    from ..analysis.identify import FREE_ACTUATOR, identify, parse_params, with_values
    from ..core.logs import read_log
    from ..studies.identify import model_table

    model = load_model(args.model)
    pinned = []
    for key, value in _pairs(args.fixed, "--fixed").items():
        params = parse_params(model, [key], free=False)
        model = with_values(model, params, [value] * len(params))
        pinned += params
    if pinned:  # the fixed values obey the model file's rules
        model = model_from_dict(model_table(model), "--fixed", Path(model.source).parent)
    free = [p for p in parse_params(model, args.free.split(",") if args.free else
                                    list(FREE_ACTUATOR)) if p not in pinned]
    if not free:
        raise InputError("command line", "--free", "at least one free parameter not --fixed")
    logs = [read_log(path, model.n) for path in args.data]
    result = identify(model, logs, free)
    if args.out:
        # deferred: these load CasADi (fracjoint --help stays fast)
        from ..studies.identify import write_outputs

        write_outputs(result, Path(args.out))
    report = result.to_json()
    if args.json:
        print(json.dumps(report))
    else:
        for name, v in report["parameters"].items():
            lo, hi = v["ci95"]
            ci = f"[{lo:.6g}, {hi:.6g}]" if lo is not None else "unidentifiable"
            print(f"{name:22s} {v['estimate']:12.6g}  95% {ci}")
        for text in report["warnings"]:
            print(f"warning: {text}")
        print(f"{result.iterations} IPOPT iterations, {result.wall_s:.1f} s"
              + (f"; wrote identified.toml, identify.json, uncertainty.toml, report.md and "
                 f"figures to {args.out}"
                 if args.out else ""))
    return 0


def add_identify(sub: argparse._SubParsersAction, scenario_options) -> Callable:
    p = sub.add_parser("identify", description="Fit the model's free parameters to logs "
                       "(output error, multiple shooting, IPOPT with CasADi derivatives): "
                       "estimates, Fisher standard errors and 95%% intervals, correlations, "
                       "noise per signal, and a warning naming what the data cannot separate.")
    p.add_argument("--model", metavar="FILE", help="model TOML: the starting values")
    p.add_argument("--data", action="append", required=True, metavar="LOG.csv",
                   help="a log (repeatable: several experiments fitted together)")
    p.add_argument("--free", metavar="KEY,...", help="free parameters: Jm (every joint), "
                   "K[1], links.m[0], ... (default: Jm,Bm,K,km,R,L,kb of every joint)")
    p.add_argument("--fixed", action="append", default=[], metavar="KEY=V",
                   help="set a value and keep it fixed (repeatable), e.g. L=0.025 or km[0]=10")
    p.add_argument("--out", metavar="DIR", help="write identified.toml, identify.json, "
                   "uncertainty.toml, report.md and its figures here")
    p.add_argument("--json", action="store_true", help="print identify.json's object")
    return _cmd_identify
