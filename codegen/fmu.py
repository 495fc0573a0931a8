"""FMI 2.0 and 3.0 Co-Simulation export: the plant, the controller and the closed loop as
FMUs.

One description, :func:`variables`, lists every variable of an FMU kind from the layouts of
:mod:`fracjoint.derive.layout` (names as the ``result.csv`` columns, ``q_1``, ``Jm_hat_2``):
``modelDescription.xml`` (either version) and the C table ``fj_fmu_vars.h`` that the FMU's
C is compiled with are both written from it, and the value reference of a variable is its
index in the core's real array. The C is one core, ``codegen/c/fj_fmu_core.c`` (the kinds,
parameter checks, stepping, saved states), and a thin layer per FMI version
(``fj_fmu2.c``, ``fj_fmu3.c``) that only translates the calls of its standard. The core
calls the generated model functions and the harness (``fj_closed_loop.h``,
``fj_operator.h``) unchanged.

The export reads a plain description of the loop, :class:`LoopData`, which
:mod:`fracjoint.sim.studies.fmu` builds from a scenario (as :mod:`.embed` reads its
``ControllerData``). The archive is deterministic: entries in a fixed order with fixed
timestamps and modes, the library compiled from relative paths with the strict flags, the
GUID a hash of the contents.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import casadi as ca
import numpy as np

from fracjoint.derive import layout
from fracjoint.derive.dynamics import derive_plant
from fracjoint.derive.errors import EnvironmentFailure, InputError, require
from fracjoint.derive.gl import GL_BLOCK
from fracjoint.derive.model import Model
from fracjoint.derive.operators import CRecord

from .build import HARNESS, HARNESS_DIR, PORTABLE, STRICT, compiler
from .generate import default_generated_dir, generate

KINDS = ("plant", "controller", "closed-loop")
KIND_CODE = {"plant": 0, "controller": 1, "closed-loop": 2}
FMI_VERSIONS = (2, 3)
CORE = ("fj_fmu_core.c", "fj_fmu_core.h")
LAYER = {2: "fj_fmu2.c", 3: "fj_fmu3.c"}  # the API layer of each FMI version
FMI_HEADERS = {2: ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h"),
               3: ("fmi3Functions.h", "fmi3FunctionTypes.h", "fmi3PlatformTypes.h")}
PLATFORM = {2: "linux64", 3: "x86_64-linux"}  # binaries/<platform>/ of each version
EXTRA = "fj_fmu_extra"  # CasADi C of the static-equilibrium gravity term
ZIP_TIME = (1980, 1, 1, 0, 0, 0)

#: SI unit and description of every block, by layout block name.
UNITS = {
    "gravity": ("m/s2", "gravitational acceleration (>= 0)"),
    "l": ("m", "link length (> 0)"), "lc": ("m", "distance to the link's centre of mass (>= 0)"),
    "m": ("kg", "link mass (> 0)"), "I": ("kg.m2", "link inertia about its centre (> 0)"),
    "Jm": ("kg.m2", "motor inertia (> 0)"), "Bm": ("N.m.s/rad", "motor damping (>= 0)"),
    "K": ("N.m/rad", "joint stiffness (> 0)"), "km": ("N.m/A", "torque constant (> 0)"),
    "R": ("Ohm", "armature resistance (> 0)"), "L": ("H", "armature inductance (> 0)"),
    "kb": ("V.s/rad", "back-EMF constant (>= 0)"),
    "Kp": ("V/A", "proportional gain of the current loop (finite)"),
    "Ki": ("V/A", "fractional integral gain of the current loop (finite)"),
    "K1": ("1", "fractional integral gain of the position loop (finite)"),
    "v_max": ("V", "voltage limit (> 0)"),
    "Jm_hat": ("kg.m2", "controller estimate of Jm (> 0)"),
    "Bm_hat": ("N.m.s/rad", "controller estimate of Bm (>= 0)"),
    "K_hat": ("N.m/rad", "controller estimate of K (> 0)"),
    "km_hat": ("N.m/A", "controller estimate of km (> 0)"),
    "accel_tau": ("s", "time constant of the filtered motor acceleration (> 0)"),
    "q": ("rad", "link angle"), "qdot": ("rad/s", "link rate"), "theta": ("rad", "motor angle"),
    "thetadot": ("rad/s", "motor rate"), "i": ("A", "armature current"),
    "u": ("V", "applied (saturated) voltage"), "e": ("rad", "tracking error q_d - q"),
    "i_d": ("A", "desired current (13)"), "i_e": ("A", "current error i - i_d (9)"),
    "v": ("V", "unsaturated voltage (17)"), "q_d": ("rad", "joint reference"),
    "thetaddot": ("rad/s2", "motor acceleration"), "phi": ("V", "voltage disturbance"),
    "time": ("s", "simulation time (the last communication point)"),
}
#: Lower bounds: (value, 1 strict > / 2 inclusive >=); no entry: any finite value.
BOUNDS = {"gravity": (0, 2), "l": (0, 1), "lc": (0, 2), "m": (0, 1), "I": (0, 1),
          "Jm": (0, 1), "Bm": (0, 2), "K": (0, 1), "km": (0, 1), "R": (0, 1), "L": (0, 1),
          "kb": (0, 2), "v_max": (0, 1), "Jm_hat": (0, 1), "Bm_hat": (0, 2), "K_hat": (0, 1),
          "km_hat": (0, 1), "accel_tau": (0, 1), "lambda1": (0, 1), "lambda2": (0, 1),
          "dt": (0, 1), "radius": (0, 1), "period": (0, 1), "substep": (0, 1)}
#: Result columns of a closed-loop run (sim.core.simulate.SIGNALS), in result.csv order.
RESULT_SIGNALS = ("q", "q_d", "qdot", "theta", "thetadot", "i", "i_d", "i_e", "u", "v", "e")


@dataclass(frozen=True)
class LoopData:
    """A scenario's closed loop as the FMU export reads it."""

    model: Model
    source: str  # the scenario file (named by errors)
    p: np.ndarray  # plant parameters (the true plant)
    k: np.ndarray  # controller parameters
    x0: np.ndarray  # initial state
    orders: tuple[float, float]  # (lambda1, lambda2) as used
    dt: float
    T: float
    accel: str  # "exact" or "filtered"
    method: str  # the operators' name ("integer" for the integer law)
    weights_in_c: bool  # the FMU computes the GL weights from the (tunable) orders
    outer: CRecord  # the operators as the C harness reads them
    inner: CRecord
    circle: bool  # the trajectory is a circle (else a joint path)
    traj: tuple[float, ...]  # fj_problem.traj
    q0_offset: np.ndarray
    rest: np.ndarray  # rest posture of the numerical inverse kinematics


@dataclass(frozen=True)
class Variable:
    """One FMI variable; its value reference is its position in :func:`variables`."""

    name: str
    causality: str  # parameter | input | output | independent
    variability: str  # fixed | tunable | continuous | discrete
    unit: str
    description: str
    start: float
    block: str  # the layout block (or scalar) it belongs to
    source: int = -1  # closed loop outputs: index in the wrapper's extended row

    @property
    def c_causality(self) -> str:
        if self.causality == "parameter":
            return "FJ_FIXED" if self.variability == "fixed" else "FJ_TUNABLE"
        return "FJ_" + self.causality.upper()


def _column(block: str, j: int) -> str:
    return f"{block}_{j + 1}"


def _block_vars(lay: layout.Layout, values: np.ndarray, causality: str, variability: str,
                suffix: str = "") -> list[Variable]:
    out = []
    for b in lay.blocks:
        unit, desc = UNITS[b.name]
        start = values[lay.slice(b.name)]
        names = [b.name] if b.scalar else [_column(b.name, j) for j in range(b.size)]
        for j, name in enumerate(names):
            joint = "" if b.scalar else f", joint {j + 1}"
            out.append(Variable(name + suffix, causality, variability, unit, desc + joint,
                                float(start[j]), b.name))
    return out


@dataclass(frozen=True)
class Spec:
    """What an FMU of ``kind`` is built from: the variables and the C constants."""

    kind: str
    variables: tuple[Variable, ...]
    offsets: dict  # C macro name -> value reference of the first entry of a group
    constants: dict  # other C macros
    tables: dict  # name -> (C type, values)

    def index(self, name: str) -> int:
        for i, v in enumerate(self.variables):
            if v.name == name:
                return i
        raise KeyError(name)


def variables(kind: str, loop: LoopData) -> Spec:
    """The variables of an FMU and the C constants that place them in the wrapper's array.

    Parameters
    ----------
    kind : str
        ``"plant"``, ``"controller"`` or ``"closed-loop"``.
    loop : LoopData
        The loop; the start values come from it.

    Returns
    -------
    Spec
        The variables (a value reference is a position) and the C constants and tables.
    """
    if kind not in KINDS:
        raise InputError(None, "kind", f"one of {', '.join(KINDS)}", kind)
    model, n, sc = loop.model, loop.model.n, loop
    vs: list[Variable] = []
    offsets: dict[str, int] = {}

    def group(macro: str, items: list[Variable]) -> None:
        offsets[macro] = len(vs)
        vs.extend(items)

    def scalar(macro, name, value, variability, unit, desc, causality="parameter"):
        group(macro, [Variable(name, causality, variability, unit, desc, float(value), name)])

    ctrl = kind in ("controller", "closed-loop")
    p_lay = plant_layout(model)
    unit, desc = UNITS["time"]
    scalar("FJ_FMU_VR_TIME", "time", 0.0, "continuous", unit, desc, "independent")
    if kind in ("plant", "closed-loop"):
        group("FJ_FMU_VR_P", _block_vars(p_lay, loop.p, "parameter", "tunable"))
    if ctrl:
        group("FJ_FMU_VR_K", _block_vars(layout.controller_params(n), loop.k, "parameter",
                                         "tunable"))
        lam1, lam2 = sc.orders
        order_note = "" if sc.weights_in_c else f" (fixed at export for {sc.method})"
        scalar("FJ_FMU_VR_LAMBDA1", "lambda1", lam1, "fixed", "1",
               "order of D^-lambda1 on e, in (0, 1]" + order_note)
        scalar("FJ_FMU_VR_LAMBDA2", "lambda2", lam2, "fixed", "1",
               "order of D^-lambda2 on i_e, in (0, 1]" + order_note)
        scalar("FJ_FMU_VR_DT", "dt", sc.dt, "fixed", "s", "controller sample (and RK4 step)")
    if kind == "closed-loop":
        traj = sc.traj
        group("FJ_FMU_VR_TRAJ", [
            Variable("center_x", "parameter", "fixed", "m", "circle centre, x", traj[0],
                     "center"),
            Variable("center_y", "parameter", "fixed", "m", "circle centre, y", traj[1],
                     "center"),
            Variable("radius", "parameter", "fixed", "m", "circle radius (> 0)", traj[2],
                     "radius"),
            Variable("period", "parameter", "fixed", "s", "time of one turn (> 0)", traj[3],
                     "period"),
            Variable("elbow", "parameter", "fixed", "1", "two-link IK branch: +1 or -1",
                     traj[4], "elbow")])
        group("FJ_FMU_VR_Q0OFF", [
            Variable(_column("q0_offset", j), "parameter", "fixed", "rad",
                     f"initial link-angle error, joint {j + 1}", float(sc.q0_offset[j]),
                     "q0_offset") for j in range(n)])
    if kind == "plant":
        q0 = layout.state(n).split(loop.x0)["q"]
        group("FJ_FMU_VR_Q0", [
            Variable(_column("q0", j), "parameter", "fixed", "rad", f"initial link angle, "
                     f"joint {j + 1} (the plant starts at rest in static equilibrium)",
                     float(q0[j]), "q0") for j in range(n)])
        scalar("FJ_FMU_VR_SUBSTEP", "substep", sc.dt, "fixed", "s",
               "longest RK4 sub-step within a communication step (> 0)")
        group("FJ_FMU_VR_U", _named(["u"], n, "input", "continuous", 0.0))
        group("FJ_FMU_VR_PHI", _named(["phi"], n, "input", "continuous", 0.0))
        outs = _named([*layout.STATE_BLOCKS, "thetaddot"], n, "output", "continuous", 0.0)
        outs += [Variable("task_x", "output", "continuous", "m", "tip position, x", 0.0,
                          "task"),
                 Variable("task_y", "output", "continuous", "m", "tip position, y", 0.0,
                          "task")]
        group("FJ_FMU_VR_OUT", outs)
    if kind == "controller":
        group("FJ_FMU_VR_X", _named(layout.STATE_BLOCKS, n, "input", "continuous", loop.x0,
                                    measured=True))
        group("FJ_FMU_VR_THDD", _named(["thetaddot"], n, "input", "continuous", 0.0,
                                       measured=True))
        q_d0 = layout.state(n).split(loop.x0)["q"] - sc.q0_offset
        group("FJ_FMU_VR_QD", _named(["q_d"], n, "input", "continuous", q_d0))
        group("FJ_FMU_VR_OUT", _named(layout.OUTPUT_BLOCKS, n, "output", "discrete", 0.0))
    if kind == "closed-loop":
        row = layout.output_row(n)
        ext = {**{(b.name, j): row.offset(b.name) + j for b in row.blocks for j in range(n)},
               **{("q_d", j): row.size + j for j in range(n)}}
        extra = {"task_x": row.size + n, "task_y": row.size + n + 1,
                 "target_x": row.size + n + 2, "target_y": row.size + n + 3}
        outs = []
        for name in RESULT_SIGNALS:
            unit, desc = UNITS[name]
            outs += [Variable(_column(name, j), "output", "discrete", unit,
                              f"{desc}, joint {j + 1}", 0.0, name, ext[(name, j)])
                     for j in range(n)]
        for name, src in extra.items():
            what = "tip position FK(q)" if name.startswith("task") else "task-space target"
            outs.append(Variable(name, "output", "discrete", "m", f"{what}, {name[-1]}", 0.0,
                                 name.split("_")[0], src))
        group("FJ_FMU_VR_OUT", outs)
        constants_next = row.size + n + 4
    else:
        constants_next = 0

    constants = {
        "FJ_FMU_KIND": KIND_CODE[kind], "FJ_FMU_NV": len(vs),
        "FJ_FMU_NOUT": sum(v.causality == "output" for v in vs),
        "FJ_FMU_NEXT": max(constants_next, 1),
        "FJ_FMU_P_K": p_lay.offset("K"), "FJ_FMU_P_KM": p_lay.offset("km"),
        "FJ_FMU_STOP": repr(float(sc.T)),
        "FJ_FMU_ACCEL_FILTERED": int(sc.accel == "filtered"),
        "FJ_FMU_GL": int(sc.weights_in_c),
        "FJ_FMU_GL_FULL": int(sc.weights_in_c and sc.outer.kind == "gl_full"),
        "FJ_FMU_GL_BLOCK": GL_BLOCK,
        "FJ_FMU_WINDOW": sc.outer.coefficients.size if sc.weights_in_c else 0,
        "FJ_FMU_METHOD": f'"{sc.method}"',
    }
    rest = sc.rest
    tables = {"fj_fmu_z0": ("double", np.r_[rest, 0.0, 0.0, rest]
                            if n != 2 else np.zeros(layout.reference_state(n).size))}
    if ctrl and not sc.weights_in_c:
        for i, op in enumerate((sc.outer, sc.inner), start=1):
            kind_name, rows, terms, c = op
            constants.update({f"FJ_FMU_KIND{i}": f"FJ_{kind_name.upper()}",
                              f"FJ_FMU_ROWS{i}": rows, f"FJ_FMU_TERMS{i}": terms,
                              f"FJ_FMU_NC{i}": c.size})
            tables[f"fj_fmu_c{i}"] = ("double", c)
    if kind == "closed-loop":
        tables["fj_fmu_out_source"] = ("int", [v.source for v in vs if v.causality == "output"])
    return Spec(kind, tuple(vs), offsets, constants, tables)


def _named(blocks, n, causality, variability, start, measured=False) -> list[Variable]:
    start = np.broadcast_to(np.asarray(start, float), (len(blocks) * n,))
    out = []
    for b, name in enumerate(blocks):
        unit, desc = UNITS[name]
        desc = ("measured " if measured else "") + desc
        out += [Variable(_column(name, j), causality, variability, unit,
                         f"{desc}, joint {j + 1}", float(start[b * n + j]), name)
                for j in range(n)]
    return out


# ------------------------------------------------------------------------------ C side

def c_header(spec: Spec, guid: str) -> str:
    """``fj_fmu_vars.h``: value references, names, start values and bounds for the wrapper."""
    vs = spec.variables
    lines = ["/* The variables of this FMU, written by `fracjoint export fmu` from the same",
             " * description as modelDescription.xml (fracjoint.codegen.fmu); do not edit. */",
             "#ifndef FJ_FMU_VARS_H", "#define FJ_FMU_VARS_H", "",
             '#include "fj_config.h"', f'#include "{EXTRA}.h"', "",
             f'#define FJ_FMU_GUID "{guid}"',
             "enum { FJ_FIXED = 0, FJ_TUNABLE = 1, FJ_INPUT = 2, FJ_OUTPUT = 3, "
             "FJ_INDEPENDENT = 4 };"]
    lines += [f"#define {k} {v}" for k, v in sorted(spec.constants.items())]
    lines += [f"#define {k} {v}" for k, v in sorted(spec.offsets.items())]
    fns = ["fj_plant_rk4", "fj_motor_accel", "fj_fk", "fj_controller_exact",
           "fj_controller_filtered", "fj_reference", "fj_fmu_gravity"]
    sz = "0"
    for f in fns:
        sz = f"FJ_FMU_MAX({sz}, {f}_SZ_W)"
    lines += ["#define FJ_FMU_MAX(a, b) ((a) > (b) ? (a) : (b))", f"#define FJ_FMU_SZ_W {sz}"]
    iw = "0"
    for f in fns:
        iw = f"FJ_FMU_MAX({iw}, {f}_SZ_IW)"
    lines += [f"#if {iw} > 64", '#error "integer work of a generated function exceeds 64"',
              "#endif", ""]

    def array(name, ctype, values):
        body = ", ".join(values) if values else "0"
        lines.append(f"static const {ctype} {name}[] = {{{body}}};")

    array("fj_fmu_names", "char *const", [f'"{v.name}"' for v in vs])
    array("fj_fmu_start", "double", [repr(v.start) for v in vs])
    array("fj_fmu_causality", "int", [v.c_causality for v in vs])
    array("fj_fmu_bound", "int", [str(BOUNDS.get(v.block, (0, 0))[1]) for v in vs])
    array("fj_fmu_min", "double", [repr(float(BOUNDS.get(v.block, (0, 0))[0])) for v in vs])
    for name, (ctype, values) in sorted(spec.tables.items()):
        fmt = repr if ctype == "double" else str
        array(name, ctype, [fmt(float(x) if ctype == "double" else int(x)) for x in values])
    lines += ["", "#endif", ""]
    return "\n".join(lines)


def plant_layout(model) -> layout.Layout:
    """The plant-parameter layout of ``model``'s structure: the one place this module asks
    :mod:`fracjoint.derive.layout` for it."""
    return layout.plant_params(model.n)


def extra_sources(model) -> dict[str, bytes]:
    """``fj_fmu_extra.c/.h``: the gravity term g(q, p) as CasADi C."""
    n = model.n
    g = derive_plant(n).gravity
    q, p = ca.SX.sym("q", n), ca.SX.sym("p", plant_layout(model).size)
    f = ca.Function("fj_fmu_gravity", [q, p], [g(q, p)], ["q", "p"], ["g"])
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{EXTRA}.c", {"with_header": True})
        cg.add(f)
        cg.generate(tmp + "/")
        return {name: (Path(tmp) / name).read_bytes() for name in (f"{EXTRA}.c", f"{EXTRA}.h")}


def fmi_headers() -> Path:
    """The FMI headers that FMPy ships (its ``c-code`` folder)."""
    fmpy = require("fmpy", "fmu")
    return Path(fmpy.__file__).parent / "c-code"


def c_units(fmi: int) -> tuple[str, ...]:
    """The translation units of an FMU of FMI version ``fmi``, in build order."""
    return ("fj_model.c", "fj_operator.c", "fj_closed_loop.c", f"{EXTRA}.c", CORE[0],
            LAYER[fmi])


def sources(spec: Spec, generated: Path, guid: str, model, fmi: int) -> dict[str, bytes]:
    """Every C file of the FMU's ``sources/`` folder, by name."""
    files = {name: (generated / name).read_bytes()
             for name in ("fj_model.c", "fj_model.h", "fj_config.h")}
    for name in (*HARNESS, "fj_operator.h", "fj_closed_loop.h", *CORE, LAYER[fmi]):
        files[name] = (HARNESS_DIR / name).read_bytes()
    files.update(extra_sources(model))
    files["fj_fmu_vars.h"] = c_header(spec, guid).encode()
    headers = fmi_headers()
    for name in FMI_HEADERS[fmi]:
        files[name] = (headers / name).read_bytes()
    return files


def compile_library(files: dict[str, bytes], identifier: str, units: tuple[str, ...]) -> bytes:
    """The shared library, compiled from relative paths (so the bytes do not depend on
    where), with the project's strict flags."""
    cc = compiler()
    with tempfile.TemporaryDirectory() as tmp:
        for name, data in files.items():
            (Path(tmp) / name).write_bytes(data)
        objects = []
        for src in units:
            extra = ["-Wno-unused-parameter"] if src in ("fj_model.c", f"{EXTRA}.c") else []
            obj = src[:-2] + ".o"
            _run_in(tmp, [cc, *STRICT, *PORTABLE, *extra, "-fPIC", "-I.", "-c", src, "-o", obj])
            objects.append(obj)
        _run_in(tmp, [cc, "-shared", "-o", f"{identifier}.so", *objects, "-lm"])
        return (Path(tmp) / f"{identifier}.so").read_bytes()


def _run_in(folder: str, cmd: list[str]) -> None:
    proc = subprocess.run(cmd, cwd=folder, capture_output=True, text=True)
    if proc.returncode != 0:
        raise EnvironmentFailure(f"the C compiler {cmd[0]} failed on the FMU sources",
                                 "check the compiler installation (and CC)",
                                 proc.stderr.strip()[-2000:])


# ------------------------------------------------------------------------------ XML

DESCRIPTIONS = {
    "plant": "the flexible-joint, electrically driven robot (RK4 inside)",
    "controller": "the fractional PI^lambda voltage controller (sampled at dt)",
    "closed-loop": "the controller and the plant in closed loop on the circle task"}


def _variable(vr: int, v: Variable) -> tuple[str, str]:
    """The attributes of a variable: those of FMI 2's ``<ScalarVariable>`` and those of its
    ``<Real>`` (FMI 3's ``<Float64>`` takes both)."""
    initial = {"output": ' initial="calculated"', "parameter": ' initial="exact"'}
    start = "" if v.causality in ("output", "independent") else f' start="{v.start!r}"'
    bound = BOUNDS.get(v.block)
    mn = f' min="{float(bound[0])!r}"' if bound else ""
    return (f'name={quoteattr(v.name)} valueReference="{vr}" causality="{v.causality}" '
            f'variability="{v.variability}"{initial.get(v.causality, "")} '
            f"description={quoteattr(v.description)}", f'unit="{v.unit}"{mn}{start}')


def model_description(spec: Spec, identifier: str, guid: str, loop: LoopData, fmi: int = 2
                      ) -> str:
    """``modelDescription.xml`` (FMI ``fmi``.0, Co-Simulation) from :func:`variables`."""
    three = fmi == 3
    s = "S" if three else "s"  # FMI 3 spells FMUState, FMI 2 FMUstate
    token = "instantiationToken" if three else "guid"
    about = f"fracjoint {spec.kind}: {DESCRIPTIONS[spec.kind]}"
    lines = ['<?xml version="1.0" encoding="UTF-8"?>',
             f'<fmiModelDescription fmiVersion="{fmi}.0"',
             f"  modelName={quoteattr(identifier)}", f'  {token}="{guid}"',
             f"  description={quoteattr(about)}",
             '  generationTool="fracjoint"',
             '  variableNamingConvention="flat"' + ("" if three else
                                                    '\n  numberOfEventIndicators="0"') + ">",
             f'  <CoSimulation modelIdentifier="{identifier}" '
             'canHandleVariableCommunicationStepSize="true" '
             f'canGetAndSetFMU{s}tate="true" canSerializeFMU{s}tate="true"'
             + ("/>" if three else ' canNotUseMemoryManagementFunctions="true">')]
    if not three:  # FMI 3 lists the sources in sources/buildDescription.xml
        lines += ["    <SourceFiles>"]
        lines += [f'      <File name="{name}"/>' for name in c_units(fmi)]
        lines += ["    </SourceFiles>", "  </CoSimulation>"]
    lines += ["  <UnitDefinitions>"]
    lines += [f'    <Unit name="{u}"/>' for u in sorted({v.unit for v in spec.variables})]
    lines += ["  </UnitDefinitions>", "  <LogCategories>",
              '    <Category name="logStatusError" description="errors"/>',
              "  </LogCategories>",
              f'  <DefaultExperiment startTime="0.0" stopTime="{float(loop.T)!r}" '
              f'stepSize="{float(loop.dt)!r}"/>', "  <ModelVariables>"]
    for vr, v in enumerate(spec.variables):
        variable, real = _variable(vr, v)
        if three:
            lines.append(f"    <Float64 {variable} {real}/>")
        else:
            lines += [f"    <ScalarVariable {variable}>", f"      <Real {real}/>",
                      "    </ScalarVariable>"]
    outs = [vr for vr, v in enumerate(spec.variables) if v.causality == "output"]
    lines += ["  </ModelVariables>", "  <ModelStructure>"]
    if three:  # by value reference
        lines += [f'    <Output valueReference="{vr}"/>' for vr in outs]
        lines += [f'    <InitialUnknown valueReference="{vr}"/>' for vr in outs]
    else:  # by 1-based index in ModelVariables
        for group in ("Outputs", "InitialUnknowns"):
            lines += [f"    <{group}>", *(f'      <Unknown index="{vr + 1}"/>' for vr in outs),
                      f"    </{group}>"]
    lines += ["  </ModelStructure>", "</fmiModelDescription>", ""]
    return "\n".join(lines)


def build_description(identifier: str, units: tuple[str, ...]) -> str:
    """``sources/buildDescription.xml`` (FMI 3): the C99 units, the include folder (the
    sources folder itself) and the math library."""
    lines = ['<?xml version="1.0" encoding="UTF-8"?>',
             '<fmiBuildDescription fmiVersion="3.0">',
             f'  <BuildConfiguration modelIdentifier="{identifier}" '
             'description="compile every source file with -I sources, link -lm">',
             '    <SourceFileSet language="C99">']
    lines += [f'      <SourceFile name="{name}"/>' for name in units]
    lines += ['      <IncludeDirectory name="."/>', "    </SourceFileSet>",
              '    <Library name="m" external="true" description="the C math library"/>',
              "  </BuildConfiguration>", "</fmiBuildDescription>", ""]
    return "\n".join(lines)


# ------------------------------------------------------------------------------ export

def export_fmu(kind: str, loop: LoopData, out: Path, fmi: int = 2) -> Path:
    """Write an FMU (a deterministic zip).

    Parameters
    ----------
    kind : str
        ``"plant"``, ``"controller"`` or ``"closed-loop"``.
    loop : LoopData
        What it holds.
    out : Path
        The ``.fmu`` file.
    fmi : int
        The FMI version, 2 or 3.

    Returns
    -------
    Path
        ``out``.
    """
    require("fmpy", "fmu")
    if fmi not in FMI_VERSIONS:
        raise InputError(None, "fmi", " or ".join(map(str, FMI_VERSIONS)), fmi)
    out = Path(out)
    if out.suffix != ".fmu":
        raise InputError(None, "out", "a file name ending in .fmu", str(out))
    if loop.model.structure.kind != "planar":
        raise InputError(loop.source, "model.file", "a planar model (FMU export of "
                         "spatial, URDF models is not supported yet)", loop.model.name)
    if kind == "closed-loop" and not loop.circle:
        raise InputError(loop.source, "trajectory.kind", "'circle' for a closed-loop FMU "
                         "(it computes the circle's reference itself)", "joint")
    spec = variables(kind, loop)
    identifier = "fracjoint_" + kind.replace("-", "_")
    generated = generated_dir(loop.model)
    draft = sources(spec, generated, "{00000000-0000-0000-0000-000000000000}", loop.model, fmi)
    h = hashlib.sha256()
    for name in sorted(draft):
        h.update(name.encode() + b"\0" + draft[name] + b"\0")
    d = h.hexdigest()
    guid = "{" + f"{d[:8]}-{d[8:12]}-{d[12:16]}-{d[16:20]}-{d[20:32]}" + "}"
    files = sources(spec, generated, guid, loop.model, fmi)
    units = c_units(fmi)
    library = compile_library(files, identifier, units)
    entries = {"modelDescription.xml": model_description(spec, identifier, guid, loop,
                                                         fmi).encode(),
               f"binaries/{PLATFORM[fmi]}/{identifier}.so": library}
    entries.update({f"sources/{name}": data for name, data in files.items()})
    if fmi == 3:
        entries["sources/buildDescription.xml"] = build_description(identifier, units).encode()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    with zipfile.ZipFile(tmp, "w") as z:
        for name in sorted(entries):
            info = zipfile.ZipInfo(name, ZIP_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = (0o755 if name.endswith(".so") else 0o644) << 16
            info.create_system = 3
            z.writestr(info, entries[name], compresslevel=9)
    tmp.replace(out)
    return out


def generated_dir(model) -> Path:
    """Generated sources of the model's structure: the packaged ones for two links."""
    packaged = default_generated_dir()
    if json.loads((packaged / "manifest.json").read_text())["model"]["links"] == model.n:
        return packaged
    folder = Path(tempfile.gettempdir()) / f"fracjoint-fmu-gen-{model.n}-{model.digest()[:12]}"
    if not (folder / "manifest.json").is_file():
        generate(model, folder)
    return folder


def variables_table(spec: Spec) -> str:
    """A Markdown table of an FMU's variables (for the README)."""
    rows = ["| name | causality | variability | unit | start | description |",
            "|---|---|---|---|---|---|"]
    rows += [f"| `{v.name}` | {v.causality} | {v.variability} | {v.unit} | "
             f"{'' if v.causality in ('output', 'independent') else f'{v.start:.6g}'} | "
             f"{v.description} |" for v in spec.variables]
    return "\n".join(rows)
