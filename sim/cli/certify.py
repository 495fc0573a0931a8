"""`fracjoint certify --rigorous`: a proof of stability in ball arithmetic, with its file."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from fracjoint.derive.errors import InputError

from ..analysis.uncertainty import make_box
from ..core.scenario import load_scenario


def _cmd_certify(args: argparse.Namespace) -> int:
    if not args.rigorous:
        raise InputError(None, "--rigorous", "the flag: certify runs the rigorous proof only "
                         "(the sampled certificate runs inside fracjoint tune)")
    scenario = load_scenario(args.scenario, args.set)
    box = make_box(args.box, "--box", scenario) if args.box else None
    pose = None
    if args.pose is not None:
        try:
            pose = np.array([float(v) for v in args.pose.split(",")])
        except ValueError:
            raise InputError("--pose", "--pose", "q1,q2,... in rad", args.pose) from None
        if pose.size != scenario.model.n:
            raise InputError("--pose", "--pose", f"{scenario.model.n} angles", args.pose)
    if args.disk_margin is not None and not 0 < args.disk_margin < 2:
        raise InputError(None, "--disk-margin", "a disk margin in (0, 2)",
                         args.disk_margin)
    if args.delay_margin is not None and not args.delay_margin > 0:
        raise InputError(None, "--delay-margin", "a delay in seconds, > 0", args.delay_margin)
    if args.workers is not None and args.workers < 1:
        raise InputError(None, "--workers", "a number of processes, >= 1", args.workers)
    from ..studies import proof  # python-flint and the prover, after the checks

    bar = _progress()
    try:
        summary = proof.prove_design(scenario, box, Path(args.out), pose=pose,
                                     disk=args.disk_margin, delay=args.delay_margin,
                                     digital=args.digital, report=bar and bar.update,
                                     workers=args.workers)
    finally:
        if bar:
            bar.close()
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(proof.summary_line(summary))
        if summary["failure"]:
            f = summary["failure"]
            print(f"failing cell: box {f['box']}, omega {f['omega']}: {f['why']}")
        for text in summary["floors_not_proved"]:
            print(f"floor {text}: not proved (stability only)", file=sys.stderr)
    return 0 if summary["proved"] else 1


def _progress():
    """On a terminal, a bar of the domain's share proved so far (else None)."""
    if not sys.stderr.isatty():
        return None
    from tqdm import tqdm  # deferred: only a terminal shows a bar

    return tqdm(total=1.0, delay=1.0, leave=False, file=sys.stderr,
                bar_format="proved {percentage:.1f}% of the domain |{bar}| [{elapsed}]")


def add_certify(sub: argparse._SubParsersAction, scenario_options) -> object:
    p = sub.add_parser("certify", help="prove stability of the linearised loop in ball "
                       "arithmetic",
                       description="Prove, in complex ball arithmetic (python-flint, the "
                       "[prove] extra), that the continuous frozen-pose linearisation has no "
                       "zero in Re s >= 0 for every point of the box and every pose on the "
                       "trajectory (or at --pose), every frequency; with --digital, that the "
                       "digital loop has no closed-loop mode with |z| >= 1. Writes "
                       "DIR/certificate.json, which `python -m fracjoint.prove.check` "
                       "re-verifies. Exit 1 when something asked for is not proved.")
    scenario_options(p, backend=False)
    p.add_argument("--box", action="append", metavar="KEY=LO:HI",
                   help="a range of the parameter box (repeatable; join keys with +)")
    p.add_argument("--pose", metavar="Q1,...", help="one frozen pose instead of the path")
    p.add_argument("--disk-margin", type=float, metavar="A",
                   help="symmetric disk-margin floor, each channel and all at once")
    p.add_argument("--delay-margin", type=float, metavar="S",
                   help="delay-margin floor in s, each channel and all at once (a delay in "
                   "front of the voltages; digital: in front of the sampled response)")
    p.add_argument("--digital", action="store_true", help="the loop as the digital controller "
                   "runs it (dt, zero-order hold, delay) instead of the continuous loop")
    p.add_argument("--rigorous", action="store_true", help="the ball-arithmetic proof")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="local processes that cover parts of the domain (default: cores)")
    p.add_argument("--out", default="out/certify", metavar="DIR",
                   help="output folder (default %(default)s)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    return _cmd_certify
