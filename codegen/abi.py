"""The C ABI of the harness, described once.

The ``fj_operator`` and ``fj_problem`` structs and the columns of an output row are listed
here, the operator kinds in the operator registry (:data:`fracjoint.derive.methods.C_KINDS`);
``fracjoint generate`` writes them into ``fj_config.h`` and the ctypes binding of the
compiled backend is built from the same lists. The library
exports ``sizeof`` and ``offsetof`` of both structs (``fj_abi_problem``,
``fj_abi_operator``) so that a test can hold the two sides together.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
from functools import cache

from fracjoint.derive import layout
from fracjoint.derive.kinematics import Circle
from fracjoint.derive.methods import C_KINDS as OPERATOR_KINDS

__all__ = ["OPERATOR_FIELDS", "OPERATOR_KINDS", "c_declarations", "ctypes_operator",
           "ctypes_problem", "problem_fields", "trajectory_vector"]


@dataclass(frozen=True)
class Field:
    """A struct member: C type (``int``, ``long``, ``real``, ``real*``, ``operator``)."""

    name: str
    ctype: str
    comment: str
    count: int | None = None  # a fixed array of this many


_KIND_NAMES = [f"FJ_{k.upper()}" for k in OPERATOR_KINDS]
OPERATOR_FIELDS = (
    Field("kind", "int", ", ".join(_KIND_NAMES[:-1]) + " or " + _KIND_NAMES[-1]),
    Field("rows", "int", "GL kinds: weights - 1; filter: number of states"),
    Field("terms", "int", "GL_FULL: direct block; GL_SOE: exponentials"),
    Field("c", "real*", "coefficients (see fj_operator.h)"),
)


@cache
def problem_fields(structure: layout.Structure | int) -> tuple[Field, ...]:
    """Members of ``fj_problem`` for a chain structure (an int: planar n links)."""
    s = layout.as_structure(structure)
    return (
        Field("steps", "long", "RK4 steps; samples are steps + 1"),
        Field("dt", "real", "controller sample = RK4 step (s)"),
        Field("p", "real*", "plant parameters (FJ_NP)"),
        Field("k", "real*", "controller parameters (FJ_NK)"),
        Field("x0", "real*", "initial state (FJ_NX)"),
        Field("q_ref", "real*", "reference rows x FJ_N row-major from ref_first, or NULL"),
        Field("ref_first", "long", "sample of q_ref's first row (chunked runs)"),
        Field("traj", "real", "circle: " + ", ".join(layout.trajectory_params(s).names()),
              layout.trajectory_params(s).size),
        Field("z0", "real", "reference solver seed (numerical IK: [q, 0..., q_rest])",
              layout.reference_state(s).size),
        Field("outer", "operator", "D^-lambda1 on e"),
        Field("inner", "operator", "D^-lambda2 on i_e"),
        Field("accel_filtered", "int", "0: measured theta'', 1: filtered derivative of theta'"),
        Field("record_every", "long", "output rows: every record_every-th sample and the last"),
        Field("delay_steps", "long", "samples from the controller's sample to its voltage's "
              "output (0: at once)"),
        Field("u_hold", "real*", "voltages applied before the first delayed output (FJ_N; "
              "NULL: zero)"),
    )


_C_TYPES = {"int": "int", "long": "long", "real": "fj_real", "real*": "const fj_real *",
            "operator": "fj_operator"}


def _struct(name: str, fields: tuple[Field, ...]) -> list[str]:
    lines = ["typedef struct {"]
    for f in fields:
        ctype = _C_TYPES[f.ctype]
        sep = "" if ctype.endswith("*") else " "
        decl = f"{ctype}{sep}{f.name}" + (f"[{f.count}]" if f.count else "") + ";"
        lines.append(f"    {decl:<28}/* {f.comment} */")
    lines.append(f"}} {name};")
    lines.append(f"#define {name.upper()}_FIELDS(X) " + " ".join(f"X({f.name})" for f in fields))
    return lines


def c_declarations(structure: layout.Structure | int) -> list[str]:
    """The ABI part of ``fj_config.h``: sizes, operator kinds, structs, output columns."""
    s = layout.as_structure(structure)
    n = s.n
    row = layout.output_row(n)
    lines = [
        f"#define FJ_N {n}  /* links = joints */",
        f"#define FJ_NX {layout.state(n).size}  /* plant state [q, q', theta, theta', i] */",
        f"#define FJ_NP {layout.plant_params(s).size}  /* plant parameters ({s.kind} chain) */",
        f"#define FJ_NK {layout.controller_params(n).size}  /* controller parameters */",
        f"#define FJ_NZ {layout.reference_state(s).size}  /* reference solver state */",
        f"#define FJ_NTRAJ {layout.trajectory_params(s).size}  /* circle parameters */",
        f"#define FJ_NTASK {s.task_dim}  /* tip position coordinates */",
        "", "typedef casadi_real fj_real;", "",
        "enum { " + ", ".join(f"FJ_{k.upper()} = {v}" for k, v in OPERATOR_KINDS.items())
        + " };", ""]
    lines += [*_struct("fj_operator", OPERATOR_FIELDS), ""]
    lines += [*_struct("fj_problem", problem_fields(s)), ""]
    lines.append(f"/* One output row per sample: {', '.join(b.name for b in row.blocks)} "
                 "(FJ_N reals each). */")
    lines.append(f"#define FJ_NCOLS {row.size}")
    lines += [f"#define FJ_COL_{b.name.upper()} {row.offset(b.name)}" for b in row.blocks]
    lines.append(f"#define FJ_NBLOCKS {len(row.blocks)}")
    lines.append("#define FJ_COLUMN_BLOCKS " + ", ".join(f'"{b.name}"' for b in row.blocks))
    return lines


def trajectory_vector(scenario) -> list[float]:
    """A scenario's circle as ``fj_problem.traj`` and the generated reference read it
    (zeros for a joint path: the harness is then always given the reference table)."""
    s, c = scenario.model.structure, scenario.trajectory
    lay = layout.trajectory_params(s)
    if not isinstance(c, Circle):
        return [0.0] * lay.size
    u, v = c.axes()
    return lay.pack({"center": c.center, "radius": c.radius, "period": c.period,
                     "elbow": scenario.elbow, "u": u, "v": v}).tolist()


def ctypes_operator(real: type = ctypes.c_double) -> type[ctypes.Structure]:
    """The ``fj_operator`` struct as a ctypes Structure (one class per real type)."""
    return _ctypes_struct("fj_operator", OPERATOR_FIELDS, real)


def ctypes_problem(structure: layout.Structure | int, real: type = ctypes.c_double
                   ) -> type[ctypes.Structure]:
    """The ``fj_problem`` struct of a chain structure as a ctypes Structure."""
    return _ctypes_struct("fj_problem", problem_fields(structure), real)


@cache
def _ctypes_struct(name: str, fields: tuple[Field, ...], real: type) -> type[ctypes.Structure]:
    types = {"int": ctypes.c_int, "long": ctypes.c_long, "real": real,
             "real*": ctypes.POINTER(real)}
    members = []
    for f in fields:
        t = ctypes_operator(real) if f.ctype == "operator" else types[f.ctype]
        members.append((f.name, t * f.count if f.count else t))
    return type(name, (ctypes.Structure,), {"_fields_": members})
