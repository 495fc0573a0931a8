"""`fracjoint embed`: the generated controller step, freestanding, for a microcontroller.

The sources of one controller: ``fj_controller.c``/``.h`` (CasADi's C of the controller
Functions alone, in the chosen precision), ``fj_config.h``, ``fje_params.[ch]`` (the
scenario's operators, gains and sample step as constants), the harness's
``fj_operator.c`` (only the operator kind in use, ``FJ_KINDS``) and ``fje_step.c``. They
are cross-compiled with zig's clang, freestanding (no libc: a ``math.h`` that declares
only what the compiler runtime has), and linked with a test firmware
(``fje_firmware.c``, linker script ``fje.ld``). The same sources are compiled for the host
with the host's compiler, in the same precision and with the same floating-point flags,
as the reference the emulated outputs are compared with.
"""

from __future__ import annotations

import ctypes
import json
import os
import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from fracjoint.derive import layout
from fracjoint.derive.controller import ACCEL_SOURCES, controller_core
from fracjoint.derive.errors import EnvironmentFailure, InputError, require
from fracjoint.derive.methods import c_memory_reals
from fracjoint.derive.model import Model
from fracjoint.derive.operators import CRecord

from . import elf as elfmod
from .abi import OPERATOR_KINDS
from .build import HARNESS_DIR, STRICT, compiler
from .functions import _renamed
from .generate import _config_header

EMBED_DIR = HARNESS_DIR / "embed"
INCLUDE_DIR = EMBED_DIR / "include"
PRECISIONS = ("float", "double")
EXTRA = "embedded"
OUTPUTS = ("u", "e", "i_d", "i_e", "v")  # the step's outputs, FJ_N reals each


@dataclass(frozen=True)
class Target:
    """A microcontroller: how zig's clang addresses it and what the figures assume."""

    name: str
    description: str
    triple: str
    cpu: str
    clock_hz: float  # the clock the control-rate estimate is stated at
    unicorn_cpu: str  # the unicorn CPU model (UC_CPU_ARM_*)
    part: str  # the reference part whose memories the footprint is checked against
    flash_capacity: int  # its flash, bytes
    ram_capacity: int  # its RAM, bytes (what .data, .bss and the stack share)


TARGETS = {
    "cortex-m4f": Target(
        "cortex-m4f", "ARM Cortex-M4F (ARMv7E-M, single-precision FPU FPv4-SP-D16)",
        "thumb-freestanding-eabihf", "cortex_m4+vfp4d16sp", 168e6, "UC_CPU_ARM_CORTEX_M4",
        "STM32F407 (1 MiB flash, 192 KiB RAM)", 1024 * 1024, 192 * 1024),
}


def fits(target: Target, flash: int, ram: int, stack: int | None) -> dict:
    """Whether a footprint fits the target's reference part (stack unknown: counted as 0)."""
    need = ram + (stack or 0)
    return {"part": target.part, "flash_capacity_bytes": target.flash_capacity,
            "ram_capacity_bytes": target.ram_capacity, "flash": flash <= target.flash_capacity,
            "ram": need <= target.ram_capacity}

# Same floating-point semantics on target and host: no contraction into fused multiply-adds,
# IEEE arithmetic; errno is not set (freestanding has none, and no result changes).
FP_FLAGS = ["-O2", "-ffp-contract=off", "-fno-math-errno"]
WARNINGS = [*STRICT, "-Wshadow", "-Wstrict-prototypes", "-Wundef", "-Wcast-align"]
GENERATED_WARNINGS = ["-Wno-unused-parameter"]  # CasADi's Functions take unused arguments
TARGET_FLAGS = ["-ffreestanding", "-ffunction-sections", "-fdata-sections",
                "-fomit-frame-pointer", "-fno-unwind-tables", "-fno-asynchronous-unwind-tables",
                "-fno-common"]
SOURCES = ("fje_unit.c",)  # includes fj_controller.c, fj_operator.c, fje_params.c, fje_step.c
FIRMWARE = "fje_firmware.c"
HOST = "fje_host.c"
# What zig's compiler runtime offers besides arithmetic helpers (include/math.h), in
# double; each has a float version named with an f.
MATH_DOUBLE = ("sin", "cos", "tan", "exp", "exp2", "log", "log2", "log10", "fabs", "floor",
               "ceil", "trunc", "round", "sqrt", "fmod", "fmax", "fmin", "fma")
MATH = MATH_DOUBLE + tuple(f"{name}f" for name in MATH_DOUBLE)
_CALL = re.compile(r"(?<![\w.])(" + "|".join(MATH_DOUBLE) + r")\(")


def check_target(name: str) -> Target:
    if name not in TARGETS:
        raise InputError(None, "target", "one of " + ", ".join(TARGETS), name)
    return TARGETS[name]


def check_precision(name: str) -> str:
    if name not in PRECISIONS:
        raise InputError(None, "precision", "one of " + ", ".join(PRECISIONS), name)
    return name


# ---- the toolchain ------------------------------------------------------------------------

def zig() -> Path:
    """The zig executable of the ``ziglang`` package (the [embedded] extra)."""
    module = require("ziglang", EXTRA)
    path = Path(module.__file__).parent / ("zig.exe" if os.name == "nt" else "zig")
    if not path.is_file():
        raise EnvironmentFailure(f"the ziglang package has no zig executable at {path}",
                                 f"reinstall it with: pip install --force-reinstall "
                                 f"'fracjoint[{EXTRA}]'")
    return path


def _output(cmd: list[str]) -> str:
    proc = subprocess.run(cmd, capture_output=True, text=True)
    return (proc.stdout or proc.stderr).strip()


def toolchain_versions() -> dict[str, str]:
    """Versions of zig, its clang, unicorn and the host compiler."""
    z = str(zig())
    unicorn = require("unicorn", EXTRA)
    clang = _output([z, "cc", "--version"]).splitlines()[0]
    host = _output([compiler(), "--version"]).splitlines()[0]
    return {"zig": _output([z, "version"]), "clang": clang, "unicorn": unicorn.__version__,
            "host_cc": host}


def _run(cmd: list[str], env: dict | None = None) -> str:
    """Run a compiler; a failure is the environment's (exit 3) with the compiler's message."""
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise EnvironmentFailure(f"{Path(cmd[0]).name} {' '.join(cmd[1:2])} failed on "
                                 f"{cmd[-1] if '-o' not in cmd else cmd[cmd.index('-o') + 1]}",
                                 "check the [embedded] extra (pip install "
                                 f"'fracjoint[{EXTRA}]') and the generated sources",
                                 (proc.stderr or proc.stdout).strip()[-3000:])
    return proc.stderr


# ---- the sources --------------------------------------------------------------------------

@dataclass(frozen=True)
class ControllerData:
    """One controller for the embedded step: what fje_params.[ch] hold."""

    model: Model
    method: str  # the operator method's name (for the report)
    accel: str  # "exact" or "filtered"
    k: np.ndarray
    dt: float
    outer: CRecord  # the operators as the C harness reads them
    inner: CRecord


def _literal(x: float, precision: str) -> str:
    """An exact C literal of ``x`` rounded to the precision (hexadecimal floating point)."""
    value = float(np.float32(x)) if precision == "float" else float(x)
    if not np.isfinite(value):
        raise ValueError(f"a non-finite constant {x!r} cannot be embedded")
    return value.hex() + ("f" if precision == "float" else "")


def _array(name: str, values: np.ndarray, precision: str) -> list[str]:
    items = [_literal(v, precision) for v in np.ravel(values)]
    lines = [f"static const fj_real {name}[{len(items)}] = {{"]
    for i in range(0, len(items), 3):
        lines.append("    " + ", ".join(items[i:i + 3]) + ",")
    return [*lines, "};"]


def controller_sources(n: int, precision: str) -> dict[str, bytes]:
    """``fj_controller.c``/``.h``: CasADi's C of ``fj_controller_exact``/``_filtered``.

    In single precision the calls CasADi writes (``fmax``, ``fmin``, ``exp``) become their
    float versions, so no value is ever widened to double (-Wdouble-promotion checks it);
    ``fmaxf``/``fminf`` give exactly the float of ``fmax``/``fmin``.
    """
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator("fj_controller.c", {"with_header": True, "casadi_real": precision,
                                                  "casadi_int": "long long int"})
        for accel in ACCEL_SOURCES:
            cg.add(_renamed(controller_core(n, accel), f"fj_controller_{accel}"))
        cg.generate(tmp + os.sep)
        files = {name: (Path(tmp) / name).read_bytes()
                 for name in ("fj_controller.c", "fj_controller.h")}
    if precision == "float":
        text = files["fj_controller.c"].decode()
        files["fj_controller.c"] = _CALL.sub(lambda m: m.group(1) + "f(", text).encode()
    return files


def params_sources(ctl: ControllerData, precision: str) -> dict[str, bytes]:
    """``fje_params.h``/``.c``: the scenario's constants for the embedded step."""
    n = ctl.model.n
    header = [
        "/* The controller's constants for fracjoint embed (operators, gains, sample step).",
        f" * Method {ctl.method}, {ctl.accel} motor acceleration, {precision} precision;",
        " * written by `fracjoint embed`, do not edit. */",
        "#ifndef FJE_PARAMS_H", "#define FJE_PARAMS_H", "", '#include "fj_config.h"', "",
        f"#define FJE_DT {_literal(ctl.dt, precision)}",
        f"#define FJE_MEM1 {c_memory_reals(ctl.outer, n)}L  /* reals of D^-lambda1's memory */",
        f"#define FJE_MEM2 {c_memory_reals(ctl.inner, n)}L  /* reals of D^-lambda2's memory */",
        f"#define FJE_CONTROLLER fj_controller_{ctl.accel}", "",
        "extern const fj_operator fje_outer, fje_inner;",
        "extern const fj_real fje_k[FJ_NK];", "", "#endif", ""]
    source = ["/* The controller's constants: see fje_params.h. */", '#include "fje_params.h"',
              ""]
    for name, op in (("outer", ctl.outer), ("inner", ctl.inner)):
        source += _array(f"fje_c_{name}", op.coefficients, precision)
        source += [f"const fj_operator fje_{name} = {{FJ_{op.kind.upper()}, {op.rows}, "
                   f"{op.terms}, fje_c_{name}}};", ""]
    k = [_literal(v, precision) for v in ctl.k]
    source += ["const fj_real fje_k[FJ_NK] = {"] + \
        ["    " + ", ".join(k[i:i + 3]) + "," for i in range(0, len(k), 3)] + ["};", ""]
    return {"fje_params.h": "\n".join(header).encode(), "fje_params.c": "\n".join(source).encode()}


def kinds_mask(ctl: ControllerData) -> int:
    return (1 << OPERATOR_KINDS[ctl.outer.kind]) | (1 << OPERATOR_KINDS[ctl.inner.kind])


def write_sources(ctl: ControllerData, precision: str, folder: Path) -> Path:
    """Every source of the embedded step and its firmware into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    files = {**controller_sources(ctl.model.n, precision), **params_sources(ctl, precision)}
    files["fj_config.h"] = _config_header(ctl.model, precision).replace(
        b'#include "fj_model.h"', b'#include "fj_controller.h"')
    for name in ("fj_operator.c", "fj_operator.h"):
        files[name] = (HARNESS_DIR / name).read_bytes()
    for name in ("fje.h", "fje_step.c", "fje_unit.c", "fje_trig.c", FIRMWARE, HOST, "fje.ld"):
        files[name] = (EMBED_DIR / name).read_bytes()
    files["include/math.h"] = (INCLUDE_DIR / "math.h").read_bytes()
    for name, data in files.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(data)
    return folder


def _flags(ctl: ControllerData, precision: str, src: Path, name: str) -> list[str]:
    flags = [*FP_FLAGS, *WARNINGS, f"-DFJ_KINDS={kinds_mask(ctl)}", "-I", str(src), "-I",
             str(src / "include")]
    if precision == "float":
        flags.append("-Wdouble-promotion")
    if name == "fje_unit.c":  # it includes CasADi's fj_controller.c
        flags += GENERATED_WARNINGS
    return flags


# ---- the firmware -------------------------------------------------------------------------

@dataclass
class Firmware:
    """A linked test firmware and what its build says about it."""

    elf: Path
    target: Target
    precision: str
    footprint: dict
    stack: dict
    runtime: dict  # math functions and compiler-runtime helpers the step reaches
    warnings: list[str]
    graph: elfmod.CallGraph


def build_firmware(ctl: ControllerData, target: Target, precision: str, out: Path,
                   ram_bytes: int | None = None) -> Firmware:
    """Cross-compile the step and link the test firmware into ``out`` (sources in out/src)."""
    z = str(zig())
    src = write_sources(ctl, precision, out / "src")
    obj = out / "obj"
    if obj.exists():
        shutil.rmtree(obj)
    obj.mkdir(parents=True)
    state = sum(c_memory_reals(op, ctl.model.n) for op in (ctl.outer, ctl.inner))
    size = 4 if precision == "float" else 8
    ram = ram_bytes or max(128 * 1024, _round_up(state * size + 64 * 1024, 64 * 1024))
    (obj / "fje.ld").write_text((src / "fje.ld").read_text().replace("@FLASH@", "1024K")
                                .replace("@RAM@", f"{ram // 1024}K"))
    arch = ["-target", target.triple, f"-mcpu={target.cpu}"]
    warnings, objects = [], []
    # zig caches compilations: a private cache makes every object (and its .su) a fresh one
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "ZIG_GLOBAL_CACHE_DIR": cache, "ZIG_LOCAL_CACHE_DIR": cache}
        for name in (*SOURCES, FIRMWARE):
            o = obj / (Path(name).stem + ".o")
            su = obj / (Path(name).stem + ".su")
            err = _run([z, "cc", *arch, *TARGET_FLAGS, *_flags(ctl, precision, src, name),
                        "-Xclang", "-stack-usage-file", "-Xclang", str(su), "-c",
                        str(src / name), "-o", str(o)], env)
            warnings += [line for line in err.splitlines() if line.strip()]
            objects.append(str(o))
    elf_path = obj / "firmware.elf"
    err = _run([z, "cc", *arch, "-T", str(obj / "fje.ld"), "-Wl,--gc-sections",
                "-Wl,-e,fje_reset", "-o", str(elf_path), *objects])
    warnings += [line for line in err.splitlines() if line.strip()]
    elf = elfmod.Elf(elf_path)
    graph = elfmod.call_graph(elf, elfmod.read_stack_usage(obj))
    stack = {}
    for root in ("fje_reset", "fje_step", "fje_init"):
        bound = elfmod.worst_stack(graph, root)
        stack[root] = {"bytes": bound.bytes, "path": bound.path, "reason": bound.reason}
    reach = reachable(graph, "fje_step")
    runtime = {"math": sorted(f for f in reach if f in MATH),
               "helpers": sorted(f for f in reach if graph.frame_source.get(f) == "code"
                                 and f not in MATH)}
    (obj / "callgraph.json").write_text(json.dumps(graph.to_json(), indent=1) + "\n")
    return Firmware(elf_path, target, precision, elf.footprint(), stack, runtime, warnings,
                    graph)


def reachable(graph: elfmod.CallGraph, root: str) -> set[str]:
    seen, todo = set(), [root]
    while todo:
        f = todo.pop()
        if f in seen or f not in graph.frames:
            continue
        seen.add(f)
        todo += graph.calls[f] + graph.tails[f]
    return seen


def tape_widths(n: int) -> tuple[int, int]:
    """Reals per sample of the step's input (y, theta'', q_d) and output (u, e, i_d, i_e, v):
    FJE_NIN and FJE_NOUT of fje.h."""
    return layout.state(n).size + 2 * n, len(OUTPUTS) * n


def _round_up(x: int, step: int) -> int:
    return -(-x // step) * step


# ---- the host reference -------------------------------------------------------------------

class HostStep:
    """The same sources built for the host (a shared library through ctypes)."""

    def __init__(self, ctl: ControllerData, precision: str, out: Path):
        cc = compiler()
        src = write_sources(ctl, precision, out / "src")
        folder = out / "host"
        folder.mkdir(parents=True, exist_ok=True)
        self.library = folder / "libfje_host.so"
        objects = []
        for name in (*SOURCES, HOST):
            o = folder / (Path(name).stem + ".o")
            _run([cc, *_flags(ctl, precision, src, name), "-fPIC", "-c", str(src / name), "-o",
                  str(o)])
            objects.append(str(o))
        tmp = folder / f".{self.library.name}.tmp"
        _run([cc, "-shared", "-o", str(tmp), *objects, "-lm"])
        os.replace(tmp, self.library)
        self.n, self.precision = ctl.model.n, precision
        self.dtype = np.float32 if precision == "float" else np.float64
        self._lib = ctypes.CDLL(str(self.library))
        self._lib.fje_state_bytes.restype = ctypes.c_long
        self._lib.fje_run_tape.restype = ctypes.c_long
        self._lib.fje_step.restype = ctypes.c_int
        self.state = np.zeros(self._lib.fje_state_bytes(), dtype=np.uint8)
        self.nin, self.nout = tape_widths(self.n)

    def _ptr(self, a: np.ndarray):
        return a.ctypes.data_as(ctypes.c_void_p)

    def run_tape(self, inputs: np.ndarray) -> np.ndarray:
        """Outputs of the firmware's loop over ``inputs`` (samples x FJE_NIN)."""
        x = np.ascontiguousarray(inputs, dtype=self.dtype)
        out = np.zeros((x.shape[0], self.nout), dtype=self.dtype)
        done = self._lib.fje_run_tape(self._ptr(self.state), ctypes.c_long(x.shape[0]),
                                      self._ptr(x), self._ptr(out))
        if done != x.shape[0]:
            raise RuntimeError(f"the controller step failed at sample {done}")
        return out

    def init(self, y0: np.ndarray) -> None:
        y = np.ascontiguousarray(y0, dtype=self.dtype)
        self._lib.fje_init(self._ptr(self.state), self._ptr(y))

    def step(self, inp: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(inp, dtype=self.dtype)
        out = np.zeros(self.nout, dtype=self.dtype)
        if self._lib.fje_step(self._ptr(self.state), self._ptr(x), self._ptr(out)):
            raise RuntimeError("the controller step failed")
        return out
