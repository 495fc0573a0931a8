"""`fracjoint tune`: robust design over an uncertainty set."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fracjoint.derive.errors import InputError

from ..analysis.tune import FREE_KEYS, parse_free
from ..analysis.uncertainty import make_box, trajectory_poses
from ..core.scenario import load_scenario

CONTROLLERS = {"fractional": ("fractional",), "integer": ("integer",),
               "both": ("fractional", "integer")}


def _cmd_tune(args: argparse.Namespace) -> int:
    from ..studies.robust import robust_design

    scenario = load_scenario(args.scenario, args.set)
    free = parse_free(args.free)
    texts = args.box or scenario.value("robust.box")
    box = make_box(texts, "--box" if args.box else scenario.source, scenario)
    poses = trajectory_poses(scenario, args.poses or scenario.value("robust.poses"))
    floor = scenario.value("robust.phase_margin") if args.phase_margin is None \
        else args.phase_margin
    if not 0 <= floor < 90:
        raise InputError("--phase-margin", "robust.phase_margin", "a floor in [0, 90) degrees",
                         floor)
    out = Path(args.out)
    report = robust_design(scenario, box, poses, float(floor), out, CONTROLLERS[args.controller],
                           free, args.seed, args.starts, args.points, _progress())
    ok = all(c["certificate"]["stable"] and c["worst_e_max"] != float("inf")
             for c in report["controllers"].values())
    if args.json:
        print(json.dumps(report))
    else:
        for kind, c in report["controllers"].items():
            cert = c["certificate"]
            print(f"{kind}: worst e_max {c['worst_e_max']:.4g} rad, "
                  f"{'certified' if cert['stable'] else 'NOT certified'} on {cert['points']} "
                  f"points (min phase margin {cert['min_phase_margin_deg']:.3g} deg), gains "
                  f"{json.dumps(c['gains'])}")
        print(f"wrote {', '.join(c['scenario_file'] for c in report['controllers'].values())}, "
              f"report.md and tune.json to {out} in {report['wall_s']:.0f} s")
    if not ok:
        print("fracjoint tune: no certified, non-diverging design for every controller; "
              "tune.json and report.md hold the best point found", file=sys.stderr)
    return 0 if ok else 1


def _progress():
    """Stage messages on a terminal (a status line with elapsed time), else nothing."""
    if not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    bar = tqdm(total=0, bar_format="{desc} [{elapsed}]", file=sys.stderr, leave=False)

    def say(text: str) -> None:
        bar.set_description_str(text)

    return say


def add_tune(sub: argparse._SubParsersAction, scenario_options) -> object:
    p = sub.add_parser("tune", help="robust design of the fractional and integer controller",
                       description="Tune gains (and orders) over an uncertainty set with IPOPT "
                       "(gradients by algorithmic differentiation), certify the result on a "
                       "dense grid of the set and the trajectory's poses, simulate it across "
                       "the set, and compare with the scenario's gains. Writes "
                       "tuned_fractional.toml, tuned_integer.toml, report.md, tune.json and "
                       "figures to --out. Exit 1 when a design cannot be certified.")
    scenario_options(p, backend=False)
    p.add_argument("--controller", choices=list(CONTROLLERS), default="both",
                   help="which controller to tune (default %(default)s)")
    p.add_argument("--free", metavar="KEY,...", help="free parameters (default: "
                   f"{','.join(FREE_KEYS)}; orders only for the fractional controller)")
    p.add_argument("--box", action="append", metavar="KEY=LO:HI",
                   help="a range of the uncertainty set (repeatable; join keys with +); "
                   "default: the scenario's robust.box")
    p.add_argument("--poses", type=int, metavar="N",
                   help="frozen poses along the trajectory (default: robust.poses)")
    p.add_argument("--phase-margin", type=float, metavar="DEG",
                   help="floor on every joint's phase margin (default: robust.phase_margin)")
    p.add_argument("--starts", type=int, default=1, metavar="N",
                   help="random starts besides the scenario's gains (default %(default)s)")
    p.add_argument("--points", type=int, default=2000, metavar="N",
                   help="certificate grid points over set x poses (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random starts")
    p.add_argument("--out", default="out/tune", metavar="DIR",
                   help="output folder (default %(default)s)")
    p.add_argument("--json", action="store_true", help="print tune.json")
    return _cmd_tune
