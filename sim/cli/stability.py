"""`fracjoint stability check|agreement|region|sensitivity`."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from fracjoint.derive.errors import InputError

from ..core.scenario import load_scenario

AGREEMENT_FACTORS = (0.2, 0.6, 1.0, 1.4, 1.8)


def joint_values(text: str | None, n: int, flag: str = "--pose",
                 what: str = "joint angles q1,...,q{n} (rad)") -> np.ndarray | None:
    """``v1,...,vn`` from the command line (None stays None); ``what`` names the values."""
    if text is None:
        return None
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != n or not all(np.isfinite(values)):
        raise InputError(None, flag, f"{n} finite " + what.format(n=n), text)
    return np.array(values)


def _fmt_margin(value, unit: str = "", scale: float = 1.0, digits: str = ".3g") -> str:
    return "none" if value is None else f"{value * scale:{digits}}{unit}"


def _margin_row(name: str, m: dict) -> str:
    return (f"{name}: disk {m['disk']:.3g}, gain {_fmt_margin(m['gain_lower'])} .. "
            f"{_fmt_margin(m['gain_upper'])}, phase {_fmt_margin(m['phase_deg'], ' deg')}, "
            f"delay {_fmt_margin(m['delay_s'], ' ms', 1e3)}")


def _cmd_check(args: argparse.Namespace) -> int:
    # deferred: these load CasADi (fracjoint --help stays fast)
    from ..analysis.stability import check

    scenario = load_scenario(args.scenario, args.set)
    report = check(scenario, joint_values(args.pose, scenario.model.n), digital=args.digital)
    if args.json:
        print(json.dumps(report))
    else:
        a = report["analysis"]
        what = (f"digital loop (dt = {a['dt']:g} s, zero-order hold, {a['delay_steps']} "
                "sample(s) of delay, the scenario's operator)" if a["digital"]
                else "continuous loop (exact s^-lambda)")
        print(f"MIMO, {what}: {'stable' if report['stable'] else 'UNSTABLE'} "
              f"({report['unstable_zeros']} closed-loop zeros in the right half-plane)")
        if report["margins"] is None:
            print("coupled margins: none (the loop is unstable)")
        else:
            print("coupled margins, broken at the motor voltages:")
            for m in report["margins"]["loop"]:
                print("  " + _margin_row(f"joint {m['joint']} (others closed)", m))
            print("  " + _margin_row("all at once", report["margins"]["all"]))
        for s in report["shortfalls"]:
            print(f"  below the floor: {s['margin']} {s['value']:.4g} < {s['floor']:.4g}")
        if a["digital"]:
            rate = report["slowest_rate_hz"]
            print("slowest controller rate keeping the floors: "
                  + ("none (not even at 1/dt)" if rate is None else f"{rate:.4g} Hz"))
        for j in report["decoupled"]:
            pm, wc = j["phase_margin_deg"], j["crossover_rad_s"]
            margin = ("no crossover" if pm is None
                      else f"phase margin {pm:.3g} deg at {wc:.4g} rad/s")
            print(f"decoupled joint {j['joint']} (alone): "
                  f"{'stable' if j['stable'] else 'UNSTABLE'} ({j['unstable_roots']} zeros), "
                  f"{margin}")
        if "matignon" in report:
            m = report["matignon"]
            if "stable" in m:
                print(f"Matignon (m = {m['m']}): {'stable' if m['stable'] else 'UNSTABLE'}, "
                      f"min |arg w| = {m['min_abs_arg_w']:.4g} against pi/2m = {m['bound']:.4g}")
        lemma = "satisfied" if report["paper_lemma"]["satisfied"] else "not satisfied"
        print(f"paper's lemma (29)/(32): {lemma} (the printed condition, not a valid test)")
    return 1 if args.assert_stable and not report["stable"] else 0


def _cmd_agreement(args: argparse.Namespace) -> int:
    # deferred: these load CasADi (fracjoint --help stays fast)
    from ..analysis.agreement import agreement, agreement_table

    rows = agreement(load_scenario(args.scenario, args.set), args.factors)
    print(json.dumps({"points": rows}) if args.json else agreement_table(rows), end="")
    if args.json:
        print()
    return 1 if any(not r["agree"] for r in rows) else 0


def _cmd_region(args: argparse.Namespace) -> int:
    # deferred: these load CasADi (fracjoint --help stays fast)
    from ..studies.region import region_study
    from .syntax import parse_axis

    x, y = parse_axis(args.x, "--x"), parse_axis(args.y, "--y")
    summary = region_study(load_scenario(args.scenario, args.set), x, y, Path(args.out),
                           args.workers, scheduler=args.scheduler, digital=args.digital)
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{summary['points']} points, {100 * summary['stable_fraction']:.1f}% stable; "
              f"wrote region.png, region.csv and region.json to {args.out}")
    return 0


def _cmd_sensitivity(args: argparse.Namespace) -> int:
    # deferred: these load CasADi (fracjoint --help stays fast)
    from ..analysis.sensitivity import sensitivity, sensitivity_table

    scenario = load_scenario(args.scenario, args.set)
    report = sensitivity(scenario, joint_values(args.pose, scenario.model.n))
    print(json.dumps(report) if args.json else sensitivity_table(report, args.rows), end="")
    if args.json:
        print()
    return 0


def add_stability(sub: argparse._SubParsersAction, scenario_options) -> Callable:
    p = sub.add_parser("stability", help="stability check, region and sensitivity analysis",
                       description="Stability of the linearised closed loop (argument principle "
                       "on the principal sheet; Matignon for commensurate orders).")
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    handlers = {}

    c = actions.add_parser("check", help="is the loop stable about a pose, with margins",
                           description="Stability verdict of the MIMO linearised loop, the coupled "
                           "loop's margins broken at the motor voltages (disk, gain, phase and "
                           "delay; each joint with the others closed, and all at once), and "
                           "each joint's decoupled loop taken alone.")
    scenario_options(c, backend=False)
    c.add_argument("--pose", metavar="q1,q2,...", help="operating pose (default: the "
                   "trajectory's start pose, held at static equilibrium)")
    c.add_argument("--digital", action="store_true", help="analyse the controller as it runs: "
                   "sampled at simulation.dt with a zero-order hold, simulation.delay_steps "
                   "samples late, with the scenario's discretised operator")
    c.add_argument("--assert-stable", action="store_true", help="exit 1 when unstable")
    c.add_argument("--json", action="store_true", help="print the report as JSON")
    handlers["check"] = _cmd_check

    a = actions.add_parser("agreement", help="linear prediction beside the nonlinear simulation",
                           description="Along the estimate factor on (Jm, Bm, K), for both "
                           "controllers: the predicted verdict beside a nonlinear simulation "
                           "holding the start pose (no voltage limit, 0.01 rad initial error).")
    scenario_options(a, backend=False)
    a.add_argument("--factors", type=float, nargs="+", default=list(AGREEMENT_FACTORS),
                   metavar="F", help="estimate factors (default 0.2 0.6 1.0 1.4 1.8)")
    a.add_argument("--json", action="store_true", help="print the rows as JSON")
    handlers["agreement"] = _cmd_agreement

    r = actions.add_parser("region", help="stability map over two scenario keys",
                           description="Classify a grid over two scenario keys (MIMO argument "
                           "principle, parallel over cores); D-decomposition boundary curves of "
                           "each joint's decoupled loop where the keys enter linearly; writes "
                           "region.png (operating point marked), region.csv, region.json.")
    scenario_options(r, backend=False)
    r.add_argument("--x", required=True, metavar="KEY=LO:HI:N",
                   help="horizontal axis; join keys with + to move them together")
    r.add_argument("--y", required=True, metavar="KEY=LO:HI:N", help="vertical axis")
    r.add_argument("--out", required=True, metavar="DIR", help="output folder")
    r.add_argument("--digital", action="store_true", help="classify the loop as the "
                   "controller runs (simulation.dt, zero-order hold, simulation.delay_steps, "
                   "the discretised operator) instead of the continuous loop")
    r.add_argument("--workers", type=int, default=None,
                   help="local processes (default: cores)")
    r.add_argument("--scheduler", metavar="ADDRESS", help="classify on the Dask cluster of "
                   "this scheduler, tcp://HOST:PORT (default: $FRACJOINT_SCHEDULER)")
    r.add_argument("--json", action="store_true", help="print the summary as JSON")
    handlers["region"] = _cmd_region

    z = actions.add_parser("sensitivity", help="exact derivatives of the margins",
                           description="Phase margin and crossover of each joint with their "
                           "derivatives with respect to every model and controller parameter "
                           "(CasADi AD through a rootfinder), and the distance to the stability "
                           "boundary along each parameter; a ranked table or JSON.")
    scenario_options(z, backend=False)
    z.add_argument("--pose", metavar="q1,q2,...", help="operating pose (default: start pose)")
    z.add_argument("--rows", type=int, default=15, help="rows of the ranked table (default 15)")
    z.add_argument("--json", action="store_true", help="print the report as JSON")
    handlers["sensitivity"] = _cmd_sensitivity

    def handler(args: argparse.Namespace) -> int:
        return handlers[args.action](args)

    return handler
