"""The ``fracjoint`` command line: one sub-command per job (CLI contract: docs/design.md).

Exit codes: 0 success, 1 the check or analysis says "no", 2 bad input (a one-line message
naming the file, key and what was expected; never a traceback), 3 the environment lacks
something (a C compiler, an optional extra; the message says how to install it), 130
interrupted (one line saying what was kept), 141 stdout closed by its reader (silent).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from importlib import metadata
from pathlib import Path

# Nothing heavy is imported here: each command's parser is built, and its modules (CasADi,
# SciPy, matplotlib, ...) imported, only when that command runs, so that `--help`,
# `--version` and bad flags answer at once. The imports inside functions below are for that.

Handler = Callable[[argparse.Namespace], int]

# name: (module with the function that adds its parser ("" = this one), that function, the
# one-line help of `fracjoint --help`)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "derive": ("", "_add_derive", "print D(q), C(q,dq)dq and g(q) of a model"),
    "operator": ("", "_add_operator", "inspect a fractional-operator approximation against "
                 "the ideal operator"),
    "simulate": ("", "_add_simulate", "run a closed-loop simulation of a scenario"),
    "reproduce": ("", "_add_reproduce", "reproduce the paper's fractional vs integer study"),
    "generate": ("", "_add_generate", "generate C sources for plant and controller"),
    "build": ("", "_add_build", "compile the generated C into a library and an executable"),
    "bench": ("", "_add_bench", "benchmarks (steps per second, generation and build time)"),
    "stability": (".stability", "add_stability", "stability check, region and sensitivity "
                  "analysis"),
    "tune": (".tune", "add_tune", "robust design of the fractional and integer controller"),
    "certify": (".certify", "add_certify", "prove stability of the linearised loop in ball "
                "arithmetic (--rigorous)"),
    "embed": (".embed", "add_embed", "cross-compile the controller step for a microcontroller "
              "and measure it in an emulator"),
    "export": (".export", "add_export", "export the plant, controller or closed loop as an "
               "FMU"),
    "montecarlo": (".montecarlo", "add_montecarlo", "Monte Carlo robustness study over "
                   "distributions"),
    "experiment": (".identify", "add_experiment", "simulate an excitation and write a log "
                   "to identify from"),
    "identify": (".identify", "add_identify", "identify model parameters from logs, with "
                 "confidence intervals"),
}
OUT_IS_FILE = {"export", "experiment"}  # commands whose --out names a file, not a folder
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as a shell reports a process ended by Ctrl-C
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE: stdout was closed by its reader (`| head`)


class _Parser(argparse.ArgumentParser):
    """argparse with two changes: a value that starts with a minus and a digit
    (``--at -0.5,0.3``, ``--alpha -1e-1``) is a value, never a flag (fracjoint has no flag
    that looks like a number), and a usage error is one line."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(r"^-\.?\d")

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _cmd_derive(args: argparse.Namespace) -> int:
    # deferred: these load CasADi (fracjoint --help stays fast)
    from fracjoint.derive.errors import InputError
    from fracjoint.derive.model import load_model

    model = load_model(args.model)
    if args.at is None and args.rate is not None:
        raise InputError("command line", "--rate", "--at as well (the state's joint angles)")
    if args.at is not None:
        return _derive_at(model, args)
    if args.json:
        raise InputError("command line", "--json", "--at (the JSON output is the terms at a state)")
    if model.structure.kind == "spatial":
        raise InputError("command line", "--at", f"a state q1,...,q{model.n}: the symbolic terms "
                         "of a spatial model are not printed, only their values at a state")
    # deferred: these load CasADi (fracjoint --help stays fast)
    from fracjoint.derive.render import render

    style = "latex" if args.latex else "text"
    print(f"# model '{model.name}' ({model.n} links), from {model.source}")
    print("# D(q) q'' + C(q, dq) dq + g(q) = K (theta - q); q relative joint angles, gravity -y\n")
    print(render(model.n, style))
    return 0


def _derive_at(model, args: argparse.Namespace) -> int:
    # deferred: these load CasADi (fracjoint --help stays fast)
    import numpy as np

    from fracjoint.derive.dynamics import link_terms

    from .stability import joint_values

    q = joint_values(args.at, model.n, "--at")
    qd = joint_values(args.rate, model.n, "--rate", "joint rates v1,...,v{n} (rad/s)")
    terms = {k: v + 0.0 for k, v in link_terms(model, q, qd).items()}  # no negative zeros
    report = {"model": model.name, "kind": model.structure.kind, "q": q.tolist(),
              "qdot": (qd if qd is not None else np.zeros(model.n)).tolist(),
              "M": terms["M"].tolist(), "g": terms["g"].tolist(), "c": terms["c"].tolist(),
              "tip": {"position": terms["position"].tolist(),
                      "rotation": terms["rotation"].tolist()}}
    if args.json:
        print(json.dumps(report))
        return 0
    with np.printoptions(precision=6, suppress=True, linewidth=100):
        print(f"# model '{model.name}' ({model.structure.kind}, {model.n} joints) at q = {q}")
        for key, title in (("M", "M(q)"), ("g", "g(q)"), ("c", "C(q, dq) dq")):
            print(f"{title}:\n{terms[key]}")
        print(f"tip position (m):\n{terms['position']}\ntip rotation:\n{terms['rotation']}")
    return 0


def _add_derive(sub: argparse._SubParsersAction, scenario_options) -> Handler:
    p = sub.add_parser("derive",
                       description="Print the link dynamics D(q), C(q,dq)dq and g(q) the "
                       "toolchain derives (recursive Newton-Euler and composite rigid bodies): "
                       "symbolically for a planar model (SymPy rendering of the CasADi "
                       "expressions), or their values and the tip frame at a state (--at), "
                       "for any model, to check a URDF against other tools.")
    p.add_argument("--model", metavar="FILE", help="model TOML file (default: the paper's robot)")
    p.add_argument("--at", metavar="q1,q2,...", help="joint angles (rad): print M, g, c and the "
                   "tip frame's position and rotation at this state")
    p.add_argument("--rate", metavar="v1,v2,...", help="joint rates (rad/s) for c = C(q,dq)dq "
                   "(default 0)")
    p.add_argument("--json", action="store_true", help="with --at: print one JSON object")
    style = p.add_mutually_exclusive_group()
    style.add_argument("--latex", action="store_true", help="print LaTeX")
    style.add_argument("--text", action="store_true", help="print plain text (default)")
    return _cmd_derive


def _cmd_operator(args: argparse.Namespace) -> int:
    # deferred: these load CasADi (fracjoint --help stays fast)
    from fracjoint.derive.methods import METHODS
    from fracjoint.derive.operators import OperatorSpec

    from ..core.io import write_text
    from ..studies import operator_report as rep

    methods = list(METHODS) if args.method == "all" else [args.method]
    spec = OperatorSpec(memory=args.memory, band=tuple(args.band), order=args.order,
                        discretization=args.discretization)
    cases = [rep.OperatorCase(m, a, replace(spec, method=m), args.dt, args.T, args.K)
             for m in methods for a in args.alpha]
    for case in cases:  # validate everything before anything is written
        rep.check_case(case)
    out = Path(args.out)
    reports = []
    for case in cases:
        where = out if len(cases) == 1 else out / f"{case.method}_alpha{case.alpha:g}"
        reports.append(rep.write_outputs(case, rep.evaluate(case), where))
    write_text(out / "summary.md", rep.summary_table(reports))
    if args.json:
        print(json.dumps(reports[0] if len(reports) == 1 else {"cases": reports}, indent=2))
    else:
        print(rep.summary_table(reports), end="")
    return 0


def _add_operator(sub: argparse._SubParsersAction, scenario_options) -> Handler:
    # deferred: these load CasADi (fracjoint --help stays fast)
    from fracjoint.derive.methods import METHODS
    from fracjoint.derive.operators import OperatorSpec
    from fracjoint.derive.rational import DISCRETIZATIONS

    spec = OperatorSpec()
    p = sub.add_parser(
        "operator", description="Compare a sampled D^alpha with the exact operator: step "
        "response against t^-alpha/Gamma(1-alpha), the relaxation y + K D^alpha y = 1 against "
        "its Mittag-Leffler closed form, and the frequency response against (jw)^alpha. Writes "
        "step.csv, relax.csv, bode.csv, their PNG plots and summary.md to --out (one subfolder "
        "per case when several methods or orders are given).")
    p.add_argument("--method", required=True, choices=[*METHODS, "all"])
    p.add_argument("--alpha", required=True, type=float, nargs="+", metavar="A",
                   help="order(s) alpha; the controller's integrals are alpha = -lambda")
    p.add_argument("--band", type=float, nargs=2, default=list(spec.band), metavar=("LO", "HI"),
                   help="rational methods: fitting band in rad/s (default %(default)s)")
    p.add_argument("--order", type=int, default=spec.order, metavar="N",
                   help="rational methods: 2N+1 pole/zero pairs (default %(default)s)")
    p.add_argument("--memory", type=float, default=spec.memory, metavar="SEC",
                   help=", ".join(m for m, d in METHODS.items() if "memory" in d.keys)
                   + ": memory length in seconds (default %(default)s)")
    p.add_argument("--discretization", choices=DISCRETIZATIONS, default=spec.discretization,
                   help="rational methods: tustin (prewarped at the band centre) or zoh "
                   "(default %(default)s)")
    p.add_argument("--dt", type=float, default=1e-3, metavar="H", help="sample step (s)")
    p.add_argument("--T", type=float, default=10.0, metavar="T", help="horizon (s)")
    p.add_argument("--K", type=float, default=1.0, help="relaxation gain (default 1)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--json", action="store_true", help="print the error figures as JSON")
    return _cmd_operator


def _cmd_simulate(args: argparse.Namespace) -> int:
    # deferred: these load CasADi (fracjoint --help stays fast)
    from ..core.scenario import load_scenario
    from ..core.simulate import simulate
    from .syntax import parse_sweep

    scenario = load_scenario(args.scenario, args.set)
    if args.sweep:
        return _sweep(args, scenario, parse_sweep(args.sweep))
    result = simulate(scenario, args.backend)
    if args.out:
        result.save(Path(args.out))
    print(json.dumps(result.metrics, indent=None if args.json else 2))
    return 1 if args.assert_stable and result.diverged else 0


def _sweep(args: argparse.Namespace, scenario, grid: list) -> int:
    # deferred: these load CasADi (fracjoint --help stays fast)
    from ..core.batch import run_metrics
    from ..core.io import write_csv, write_json

    scenarios = [scenario.updated(dict(point)) for point in grid]  # all validated first
    results = run_metrics(scenarios, args.backend, workers=args.workers,
                          scheduler=args.scheduler)
    rows = [{**{k: v for k, v in point}, **metrics} for point, metrics in zip(grid, results,
                                                                            strict=True)]
    if args.out:
        out = Path(args.out)
        keys = [k for k, _ in grid[0]]
        numeric = [k for k, v in rows[0].items() if isinstance(v, int | float)]
        write_csv(out / "sweep.csv", {k: [float(r[k]) for r in rows] for k in numeric})
        write_json(out / "sweep.json", {"keys": keys, "runs": rows})
    print(json.dumps({"runs": rows}, indent=None if args.json else 2))
    diverged = any(r["diverged"] for r in rows)
    return 1 if args.assert_stable and diverged else 0


def _scenario_options(p: argparse.ArgumentParser, backend: bool = True) -> None:
    p.add_argument("--scenario", metavar="FILE", help="scenario TOML (default: the paper's)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one scenario key by its dotted path (repeatable), e.g. "
                   "controller.kind=integer")
    if backend:
        # deferred: these load CasADi (fracjoint --help stays fast)
        from ..core.simulate import BACKENDS, DEFAULT_BACKEND

        p.add_argument("--backend", choices=list(BACKENDS), default=DEFAULT_BACKEND,
                       help="simulation backend (default %(default)s)")


def _add_simulate(sub: argparse._SubParsersAction, scenario_options) -> Handler:
    p = sub.add_parser("simulate",
                       description="Simulate the cascaded PI^lambda voltage control loop of a "
                       "scenario (fixed-step RK4 plant, controller sampled with zero-order hold) "
                       "and print its metrics; --out saves result.npz, result.csv and "
                       "metrics.json.")
    scenario_options(p)
    p.add_argument("--out", metavar="DIR", help="folder for the results")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON line")
    p.add_argument("--sweep", action="append", default=[], metavar="KEY=LO:HI:N",
                   help="run a batch over a grid (repeat for a product; KEY=a,b,c lists "
                   "values); writes sweep.csv and sweep.json with one metrics row per run")
    p.add_argument("--workers", type=int, default=None,
                   help="local sweep processes (default: cores)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run the sweep on the Dask cluster "
                   "of this scheduler, tcp://HOST:PORT (default: $FRACJOINT_SCHEDULER, else "
                   "local processes)")
    p.add_argument("--assert-stable", action="store_true",
                   help="exit 1 when a run diverges")
    return _cmd_simulate


def _cmd_reproduce(args: argparse.Namespace) -> int:
    # deferred: these load CasADi (fracjoint --help stays fast)
    from ..core.scenario import load_scenario

    scenario = load_scenario(args.scenario, args.set)  # before matplotlib loads
    from ..studies.reproduce import metrics_table, reproduce

    label = (args.scenario or "paper (packaged)") + (" (with --set)" if args.set else "")
    metrics = reproduce(Path(args.out), scenario, args.backend, label)
    if args.json:
        print(json.dumps(metrics))
    else:
        print(metrics_table(metrics))
        print(f"\nwrote figures, metrics.json and report.md to {args.out} "
              f"in {metrics['wall_s']:.1f} s")
    return 0


def _add_reproduce(sub: argparse._SubParsersAction, scenario_options) -> Handler:
    p = sub.add_parser("reproduce",
                       description="Simulate fractional and integer order for "
                       "actuator estimates 0.2 and 1.8 x (Jm, Bm, K) and exact estimates; write "
                       "the paper's Figs 2-6, metrics.json and report.md.")
    scenario_options(p)
    p.add_argument("--out", default="out/reproduce", metavar="DIR",
                   help="output folder (default out/reproduce)")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    return _cmd_reproduce


def _cmd_generate(args: argparse.Namespace) -> int:
    # deferred: these load CasADi (fracjoint --help stays fast)
    from fracjoint.codegen import generate as gen
    from fracjoint.derive.errors import InputError
    from fracjoint.derive.model import load_model

    model = load_model(args.model)
    out = Path(args.out) if args.out else gen.default_generated_dir()
    if not args.out and not args.check and not gen.is_source_checkout(out):
        raise InputError("command line", "--out", "an output folder: without --out, generate "
                         "writes the generated/ folder of a source checkout only, and this "
                         f"installation's ({out}) is an installed package")
    if args.check:
        result = gen.check(model, out, args.precision)
        if not result.stale:
            print(f"{out}: up to date")
            return 0
        fix = "fracjoint generate" + (f" --model {args.model}" if args.model else "") + \
            (f" --out {args.out}" if args.out else "")
        print(f"{out}: stale: {', '.join(result.stale)}\n"
              f"  generated by {_versions(result.generated_by)}; this is "
              f"{_versions(result.current)}\n  to fix: {fix}", file=sys.stderr)
        return 1
    files = gen.generate(model, out, args.precision)
    print(f"wrote {len(files)} files to {out} for model '{model.name}' ({model.n} links)")
    return 0


def _versions(v: dict) -> str:
    return ", ".join(f"{k} {v[k]}" for k in sorted(v)) if v else "unknown versions"


def _add_generate(sub: argparse._SubParsersAction, scenario_options) -> Handler:
    # deferred: these load CasADi (fracjoint --help stays fast)
    from fracjoint.codegen.generate import PRECISIONS

    p = sub.add_parser("generate",
                       description="Generate C99 sources (plant ODE, RK4 step, motor "
                       "acceleration, forward kinematics, controller, reference) and "
                       "manifest.json for a model. Deterministic and atomic.")
    p.add_argument("--model", metavar="FILE", help="model TOML file (default: the paper's robot)")
    p.add_argument("--out", metavar="DIR", help="output folder (default: generated/ of the "
                   "source checkout; an installed package needs --out)")
    p.add_argument("--check", action="store_true",
                   help="regenerate in a temporary folder and compare; exit 1 if stale")
    p.add_argument("--precision", choices=PRECISIONS, default=PRECISIONS[0],
                   help="floating-point type of the generated code (default %(default)s)")
    return _cmd_generate


def _cmd_build(args: argparse.Namespace) -> int:
    # deferred: these load CasADi (fracjoint --help stays fast)
    from fracjoint.codegen.build import build
    from fracjoint.codegen.generate import default_generated_dir
    from fracjoint.derive.errors import InputError

    from ..core.scenario import load_scenario

    scenario = load_scenario(args.scenario, args.set) if args.scenario or args.set else None
    generated = Path(args.generated) if args.generated else default_generated_dir()
    result = build(generated, Path(args.out) if args.out else None, sanitize=args.sanitize)
    if scenario is not None:  # checked before the build, written after it
        from ..core.closed_loop import build_closed_loop
        from ..core.compiled import write_run_file

        if scenario.model.structure != result.structure:
            raise InputError(scenario.source, "model.file", f"a model with {result.links} "
                             f"{result.kind} joints, like the generated sources",
                             scenario.model.name)
        write_run_file(build_closed_loop(scenario), result.folder / "run.txt")
    print(json.dumps(asdict(result), indent=2))
    return 0


def _add_build(sub: argparse._SubParsersAction, scenario_options) -> Handler:
    p = sub.add_parser("build",
                       description="Compile generated sources and the C harness with the "
                       "system compiler: a shared library (name carries a content hash) for "
                       "`simulate --backend compiled` and the standalone fracjoint_sim.")
    p.add_argument("--generated", metavar="DIR", help="generated sources (default: the "
                   "package's generated/)")
    p.add_argument("--out", metavar="DIR", help="build folder (default: the cache, "
                   "$FRACJOINT_CACHE or ~/.cache/fracjoint/build/HASH)")
    p.add_argument("--sanitize", action="store_true",
                   help="build with AddressSanitizer and UBSan")
    p.add_argument("--scenario", metavar="FILE",
                   help="also write run.txt, the scenario as a run file for fracjoint_sim")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="scenario override for run.txt (repeatable)")
    return _cmd_build


def _cmd_bench(args: argparse.Namespace) -> int:
    # deferred: these load CasADi (fracjoint --help stays fast)
    from ..studies.bench import bench, table

    report = bench()
    print(json.dumps(report) if args.json else table(report), end="\n" if args.json else "")
    return 0


def _add_bench(sub: argparse._SubParsersAction, scenario_options) -> Handler:
    p = sub.add_parser("bench",
                       description="Closed-loop steps per second of the compiled backend, the "
                       "CasADi backend and a plain NumPy loop on the paper scenario (gl-short "
                       "and oustaloup operators), side by side in one run, with generation "
                       "and build times.")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    return _cmd_bench


def _version() -> str:

    try:
        return metadata.version("fracjoint")
    except metadata.PackageNotFoundError:  # a source tree that was never installed
        return "unknown"


def build_parser(command: str | None = None) -> tuple[argparse.ArgumentParser,
                                                      dict[str, Handler]]:
    """The argument parser with ``command``'s options (the others by name and help only,
    which is all that ``fracjoint --help`` shows), and the handler of ``command``."""
    parser = _Parser(
        prog="fracjoint",
        description="Fractional-order PI^lambda voltage control of flexible-joint, "
        "electrically driven robots: models, C code generation, simulation, stability.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    handlers = {}
    for name, (module, adder, text) in COMMANDS.items():
        if name != command:
            sub.add_parser(name, help=text, add_help=False)
            continue
        where = importlib.import_module(module, __package__) if module else sys.modules[__name__]
        handlers[name] = getattr(where, adder)(sub, _scenario_options)
    return parser, handlers


def _command(argv: Sequence[str]) -> str | None:
    """The command named in ``argv`` (None for none, an unknown one, or top-level help)."""
    for arg in argv:
        if arg in ("-h", "--help", "--version"):
            return None
        if not arg.startswith("-"):
            return arg if arg in COMMANDS else None
    return None


def _interrupted(args: argparse.Namespace | None) -> str:
    """What an interrupt leaves behind and how to go on."""
    if args is not None and args.command == "montecarlo" and \
            os.path.exists(os.path.join(args.out, "samples.parquet")):
        return (f"the samples finished so far are saved in {args.out}/samples.parquet; run the "
                "same command with --resume to continue")
    return "nothing half-written is left (files are written whole); run the command again"


def _quiet_stdout() -> None:
    """After a broken pipe: point stdout at /dev/null, so that the exit flush stays silent."""
    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (OSError, ValueError):  # no real file behind sys.stdout (a test's capture)
        pass


def _flagged(exc, args: argparse.Namespace):
    """A library error naming one of the command's arguments, as naming its flag: the
    library speaks of the ``y`` axis holding a key, or of ``kind`` (no file), the command
    line of ``--y`` and ``--kind``."""
    names = vars(args)
    if exc.source in names:  # the argument the offending value came in
        return type(exc)(_flag(exc.source), exc.key, exc.expected, exc.got)
    if exc.source is None and exc.key in names:
        return type(exc)(_flag(exc.key), exc.key, exc.expected, exc.got)
    return exc


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit code (the console script exits with it)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    command, args = _command(argv), None
    try:
        parser, handlers = build_parser(command)
        args = parser.parse_args(argv)
        from fracjoint.derive.errors import EnvironmentFailure, InputError  # loads CasADi

        from ..core.io import check_output

        try:
            if getattr(args, "out", None) is not None and not getattr(args, "check", False):
                # before any work starts (generate --check only reads its --out)
                check_output(args.out, "--out", file=args.command in OUT_IS_FILE)
            code = handlers[args.command](args)
            sys.stdout.flush()  # a broken pipe shows here, not at exit
            return code
        except InputError as exc:
            print(f"fracjoint {args.command}: error: {_flagged(exc, args)}", file=sys.stderr)
            return 2
        except EnvironmentFailure as exc:
            print(f"fracjoint {args.command}: environment: {exc}", file=sys.stderr)
            return 3
    except KeyboardInterrupt:
        print(f"fracjoint{' ' + command if command else ''}: interrupted; "
              f"{_interrupted(args)}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        _quiet_stdout()
        return EXIT_BROKEN_PIPE


def run() -> None:
    """Console-script entry point."""
    # One BLAS thread per process unless the user says otherwise, set before NumPy loads: the
    # linear algebra here is small (n x 5n loops, least squares of a few thousand rows) and
    # runs in worker pools, where OpenBLAS's threads only oversubscribe the cores (a Sobol
    # chaos fit took 43 s with them on a busy 2-core machine, 1 s without).
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    sys.exit(main())


if __name__ == "__main__":  # pragma: no cover
    run()
