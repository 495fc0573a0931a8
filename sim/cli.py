"""The ``fracjoint`` command line: one sub-command per job (DESIGN.md, CLI contract).

Exit codes: 0 success, 1 the check or analysis says "no", 2 bad input (a one-line message
naming the file, key and what was expected; never a traceback).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from fracjoint.derive.errors import InputError

Handler = Callable[[argparse.Namespace], int]


def _cmd_derive(args: argparse.Namespace) -> int:
    from fracjoint.derive.model import load_model
    from fracjoint.derive.render import render

    model = load_model(args.model)
    style = "latex" if args.latex else "text"
    print(f"# model '{model.name}' ({model.n} links), from {model.source}")
    print("# D(q) q'' + C(q, dq) dq + g(q) = K (theta - q); q relative joint angles, gravity -y\n")
    print(render(model.n, style))
    return 0


def _add_derive(sub: argparse._SubParsersAction) -> Handler:
    p = sub.add_parser("derive", help="print D(q), C(q,dq)dq and g(q) of a model",
                       description="Print the symbolic link dynamics D(q), C(q,dq)dq and g(q) "
                       "derived from the model's Lagrangian (SymPy rendering of the CasADi "
                       "expressions the toolchain uses).")
    p.add_argument("--model", metavar="FILE", help="model TOML file (default: the paper's robot)")
    style = p.add_mutually_exclusive_group()
    style.add_argument("--latex", action="store_true", help="print LaTeX")
    style.add_argument("--text", action="store_true", help="print plain text (default)")
    return _cmd_derive


# Sub-commands whose issue has not landed yet: name -> (help, what delivers it).
_PENDING = {
    "operator": "inspect a fractional-operator approximation against the ideal operator",
    "simulate": "run a closed-loop simulation of a scenario",
    "reproduce": "reproduce the paper's fractional vs integer study",
    "generate": "generate C sources for plant and controller",
    "build": "compile the generated C into a library and an executable",
    "stability": "stability check, region and sensitivity analysis",
    "bench": "benchmarks (steps per second, generation and build time)",
}


def _add_pending(sub: argparse._SubParsersAction, name: str, text: str) -> Handler:
    p = sub.add_parser(name, help=f"{text} (not yet available)", description=text)
    p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)

    def handler(args: argparse.Namespace) -> int:
        print(f"fracjoint {name}: not yet available in this version", file=sys.stderr)
        return 1

    return handler


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, Handler]]:
    """The argument parser and the handler of each sub-command."""
    parser = argparse.ArgumentParser(
        prog="fracjoint",
        description="Fractional-order PI^lambda voltage control of flexible-joint, "
        "electrically driven robots: models, C code generation, simulation, stability.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    handlers = {"derive": _add_derive(sub)}
    for name, text in _PENDING.items():
        handlers[name] = _add_pending(sub, name, text)
    return parser, handlers


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit code (the console script exits with it)."""
    parser, handlers = build_parser()
    args = parser.parse_args(argv)
    try:
        return handlers[args.command](args)
    except InputError as exc:
        print(f"fracjoint {args.command}: error: {exc}", file=sys.stderr)
        return 2


def run() -> None:
    """Console-script entry point."""
    sys.exit(main())


if __name__ == "__main__":  # pragma: no cover
    run()
