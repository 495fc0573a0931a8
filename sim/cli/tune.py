"""`fracjoint tune`: robust design over an uncertainty set."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fracjoint.derive.errors import InputError

from ..analysis.certify import MIN_POINTS
from ..analysis.margins import Floors
from ..analysis.tune import FREE_KEYS
from ..analysis.uncertainty import make_box, trajectory_poses
from ..core.scenario import load_scenario

CONTROLLERS = {"fractional": ("fractional",), "integer": ("integer",),
               "both": ("fractional", "integer")}


def parse_free(text: str | None, source: str = "--free") -> tuple[str, ...]:
    """``Kp,Ki,K1,lambda1,lambda2`` (default all), with or without ``controller.``."""
    if text is None:
        return FREE_KEYS
    keys = tuple(k.strip().removeprefix("controller.") for k in text.split(",") if k.strip())
    for key in keys:
        if key not in FREE_KEYS:
            raise InputError(source, key, "a gain or an order: one of " + ", ".join(FREE_KEYS))
    if not keys:
        raise InputError(source, "free", "at least one of " + ", ".join(FREE_KEYS))
    return keys


FLOORS = (("disk", "disk_margin", "--disk-margin"), ("delay_s", "delay_margin", "--delay-margin"),
          ("gain", "gain_margin", "--gain-margin"), ("phase_deg", "phase_margin",
                                                     "--phase-margin"))


def _floors(args: argparse.Namespace, scenario):
    """The margin floors: each flag, else the scenario's robust table."""
    values = {}
    for field, key, flag in FLOORS:
        given = getattr(args, key)
        value = scenario.value(f"robust.{key}") if given is None else given
        if given is not None:  # validate a flag as the scenario key would be
            try:
                scenario.updated({f"robust.{key}": given})
            except InputError as exc:
                raise InputError(flag, exc.key, exc.expected, given) from None
        values[field] = value
    return Floors(**values)


def _cmd_tune(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario, args.set)
    if args.delay_steps is not None:
        scenario = scenario.updated({"simulation.delay_steps": args.delay_steps})
    free = parse_free(args.free)
    texts = args.box or scenario.value("robust.box")
    box = make_box(texts, "--box" if args.box else scenario.source, scenario)
    count = scenario.value("robust.poses") if args.poses is None else args.poses
    if count < 1:
        raise InputError("--poses", "robust.poses", "an integer number of poses >= 1", count)
    if args.starts < 0:
        raise InputError("--starts", "--starts", "an integer >= 0", args.starts)
    poses = trajectory_poses(scenario, count)
    floors = _floors(args, scenario)
    out = Path(args.out)
    kinds = CONTROLLERS[args.controller]
    if args.rigorous and args.front:
        raise InputError("--rigorous", "--rigorous", "a single design: not with --front")
    # after the checks: the studies load CasADi and SciPy (fracjoint --help stays fast)
    from ..studies.proof import ready
    from ..studies.robust import front, robust_design
    from ..studies.tune_report import not_certified, rigorous_text

    if args.rigorous:
        ready(scenario, box, not args.continuous)  # before the tuning rather than after it

    if args.front:
        report = front(scenario, box, poses, floors, out, kinds, free, args.seed, args.starts,
                       args.points, _progress(), digital=not args.continuous)
        if args.json:
            print(json.dumps(report))
        else:
            for kind, rows in report["controllers"].items():
                done = [r for r in rows if r["certified"]]
                top = report["max_disk"].get(kind)
                print(f"{kind}: {len(done)} of {len(rows)} floors certified"
                      + (f"; max-min design certified at disk >= {top['floor']:g}"
                         if top and top["certified"] else "; no max-min design certified"))
            print(f"wrote front.json, front.png and a scenario per point to {out} in "
                  f"{report['wall_s']:.0f} s")
        return 0
    report = robust_design(scenario, box, poses, floors, out, kinds, free, args.seed,
                           args.starts, args.points, _progress(), digital=not args.continuous,
                           rigorous=args.rigorous)
    ok = all(c["certificate"]["certified"] and c["worst_e_max"] != float("inf")
             and c.get("rigorous", {"stable": not args.rigorous})["stable"]
             for c in report["controllers"].values())
    if args.json:
        print(json.dumps(report))
    else:
        for kind, c in report["controllers"].items():
            cert = c["certificate"]
            m = cert["margins"]
            # no margins where the loop is unstable somewhere on the grid
            disk = "none" if m["disk"] is None else f"{m['disk']:.3g}"
            delay = "none" if m["delay_s"] is None else f"{1e3 * m['delay_s']:.3g} ms"
            print(f"{kind}: worst e_max {c['worst_e_max']:.4g} rad, "
                  f"{'certified' if cert['certified'] else 'NOT certified'} on "
                  f"{cert['points']} points (min disk margin {disk}, min delay "
                  f"margin {delay}), gains {json.dumps(c['gains'])}")
            if not cert["certified"]:
                print(f"  why: {not_certified(cert)}")
            if "rigorous" in c:
                print(f"  rigorous: {rigorous_text(c['rigorous'])}")
        print(f"wrote {', '.join(c['scenario_file'] for c in report['controllers'].values())}, "
              f"report.md and tune.json to {out} in {report['wall_s']:.0f} s")
    if not ok:
        print("fracjoint tune: no certified, non-diverging design for every controller "
              "(report.md says why); tune.json and report.md hold the best point found",
              file=sys.stderr)
    return 0 if ok else 1


def _progress():
    """Stage messages on a terminal (a status line with elapsed time), else nothing."""
    if not sys.stderr.isatty():
        return None
    from tqdm import tqdm  # deferred: only a terminal shows a bar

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
    p.add_argument("--disk-margin", type=float, metavar="A", help="floor on the coupled "
                   "disk margin, loop at a time and all at once (default: robust.disk_margin)")
    p.add_argument("--delay-margin", type=float, metavar="S", help="floor on the coupled "
                   "delay margin in seconds (default: robust.delay_margin)")
    p.add_argument("--gain-margin", type=float, metavar="G", help="floor on the coupled gain "
                   "margins, a factor >= 1 each way (default: robust.gain_margin)")
    p.add_argument("--phase-margin", type=float, metavar="DEG",
                   help="floor on the coupled phase margin (default: robust.phase_margin)")
    p.add_argument("--delay-steps", type=int, default=1, metavar="D", help="computation delay "
                   "of the digital loop in samples, simulation.delay_steps (default "
                   "%(default)s: the voltage of a sample is output at the next)")
    p.add_argument("--continuous", action="store_true", help="margins of the continuous loop "
                   "(exact s^-lambda) instead of the digital loop as it runs")
    p.add_argument("--front", action="store_true", help="tune both controllers at disk-margin "
                   "floors 0.1, 0.2, ... upwards while either certifies; writes front.json, "
                   "front.png and a tune folder per floor")
    p.add_argument("--rigorous", action="store_true", help="also prove each certified design "
                   "in ball arithmetic (the continuous frozen-pose loop over the set x the "
                   "whole trajectory, with the disk floor; the [prove] extra), as fracjoint "
                   "certify --rigorous; exit 1 unless proved")
    p.add_argument("--starts", type=int, default=1, metavar="N",
                   help="random starts besides the scenario's gains (default %(default)s)")
    p.add_argument("--points", type=int, default=MIN_POINTS, metavar="N",
                   help="certificate grid points over set x poses (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random starts")
    p.add_argument("--out", default="out/tune", metavar="DIR",
                   help="output folder (default %(default)s)")
    p.add_argument("--json", action="store_true", help="print tune.json")
    return _cmd_tune
