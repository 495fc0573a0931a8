"""`fracjoint export fmu`: the plant, the controller or the closed loop as an FMU."""

from __future__ import annotations

import argparse
from pathlib import Path

from fracjoint.codegen.fmu import KINDS
from fracjoint.derive.errors import InputError, require

from ..core.scenario import load_scenario


def _cmd_export(args: argparse.Namespace) -> int:
    from fracjoint.codegen.fmu import FMI_VERSIONS

    from ..studies.fmu import export_fmu  # the closed loop loads CasADi

    if args.fmi not in FMI_VERSIONS:
        raise InputError("--fmi", "fmi", " or ".join(map(str, FMI_VERSIONS)), args.fmi)
    require("fmpy", "fmu")
    sets = list(args.set) + ([f"model.file={Path(args.model).resolve()}"] if args.model else [])
    scenario = load_scenario(args.scenario, sets)
    out = export_fmu(args.kind, scenario, Path(args.out), args.fmi)
    print(f"wrote {out} ({args.kind}, FMI {args.fmi}.0 Co-Simulation)")
    return 0


def add_export(sub: argparse._SubParsersAction, scenario_options) -> object:
    p = sub.add_parser("export",
                       description="Export a Co-Simulation FMU (FMI 2.0 or 3.0) built from the "
                       "generated C and the harness: modelDescription.xml, the Linux x86-64 "
                       "library (binaries/linux64 for FMI 2, binaries/x86_64-linux for FMI "
                       "3) and sources/ (with buildDescription.xml for FMI 3). Every model "
                       "parameter, gain, order and estimate is a parameter of the FMU. Needs "
                       "the [fmu] extra (fmpy).")
    p.add_argument("format", choices=["fmu"], help="the export format")
    p.add_argument("--kind", choices=KINDS,
                   default="closed-loop", help="what the FMU holds (default %(default)s)")
    p.add_argument("--fmi", type=int, default=2, metavar="2|3",
                   help="FMI version: 2 (2.0) or 3 (3.0); default %(default)s")
    p.add_argument("--model", metavar="FILE", help="model TOML (sets model.file)")
    scenario_options(p, backend=False)
    p.add_argument("--out", required=True, metavar="NAME.fmu", help="the FMU file to write")
    return _cmd_export
