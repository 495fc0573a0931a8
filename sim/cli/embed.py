"""`fracjoint embed`: the controller step cross-compiled, emulated and measured."""

from __future__ import annotations

import argparse
from pathlib import Path

from fracjoint.codegen.embed import PRECISIONS, TARGETS, check_precision, check_target

from ..core.scenario import load_scenario


def _cmd_embed(args: argparse.Namespace) -> int:
    # deferred: these load CasADi (fracjoint --help stays fast)
    from ..studies.embed import check_samples, dumps, embed, summary

    check_target(args.target)
    check_precision(args.precision)
    scenario = load_scenario(args.scenario, args.set)
    check_samples(args.samples, scenario)
    report = embed(scenario, args.target, args.precision, Path(args.out), args.samples)
    print(dumps(report) if args.json else summary(report))
    return 0


def add_embed(sub: argparse._SubParsersAction, scenario_options) -> object:
    # deferred: these load CasADi (fracjoint --help stays fast)
    from ..studies.embed import DEFAULT_SAMPLES, MIN_SAMPLES

    p = sub.add_parser("embed", description="Cross-compile the scenario's controller step (the "
                       "generated controller and the operators' history and update) "
                       "freestanding for the target with zig's clang, link a test firmware, "
                       "and run it in the unicorn emulator on controller inputs recorded from "
                       "a host closed-loop run. Reports flash, RAM and stack, instructions per "
                       "step and the control rate they imply, the difference from the same "
                       "sources built for the host, and the closed loop with the step in the "
                       "chosen precision. Writes embed.json, tape.npz, the sources (src/) "
                       "and the build (obj/) to --out. Needs the [embedded] extra.")
    scenario_options(p, backend=False)
    p.add_argument("--target", required=True, help=f"microcontroller: {', '.join(TARGETS)}")
    p.add_argument("--precision", default="float",
                   help=f"floating-point type of the step ({', '.join(PRECISIONS)}; default "
                   "%(default)s)")
    p.add_argument("--samples", type=int, default=DEFAULT_SAMPLES, metavar="N",
                   help=f"recorded inputs fed to the firmware (at least {MIN_SAMPLES}; "
                   "default %(default)s)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--json", action="store_true", help="print embed.json as one JSON line")
    return _cmd_embed
