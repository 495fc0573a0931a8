"""`fracjoint generate`: C99 sources of a model's Functions, deterministic and atomic.

The output folder holds ``fj_model.c``/``fj_model.h`` (CasADi's code generator),
``fj_config.h`` (sizes for the hand-written harness), ``manifest.json`` and a README. The
bytes depend only on the model's structure, fracjoint's and CasADi's versions and the
precision; a run writes into a temporary folder and swaps it into place, so a failure
leaves the previous output untouched.
"""

from __future__ import annotations

import filecmp
import hashlib
import json
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import casadi as ca

import fracjoint.generated
from fracjoint.derive import layout
from fracjoint.derive.gl import GL_BLOCK, block_memory_reals
from fracjoint.derive.methods import footprint_operators
from fracjoint.derive.model import Model
from fracjoint.derive.operators import OperatorSpec

from .abi import c_declarations
from .functions import model_functions

PRECISIONS = ("double", "float")
SOURCE = "fj_model"
_NON_OPS = {ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST}


def default_generated_dir() -> Path:
    """The ``generated/`` folder of this installation (the repository's in a checkout)."""
    return Path(fracjoint.generated.__file__).parent


def is_source_checkout(folder: Path) -> bool:
    """Whether ``folder`` is the ``generated/`` folder of a source checkout (not site-packages).

    A checkout has the project's ``pyproject.toml`` and ``derive/`` beside ``generated/``.
    """
    root = Path(folder).resolve().parent
    return (root / "pyproject.toml").is_file() and (root / "derive" / "layout.py").is_file()


def versions() -> dict[str, str]:
    return {"fracjoint": metadata.version("fracjoint"), "casadi": ca.__version__}


def _operation_count(f: ca.Function) -> int:
    return sum(1 for k in range(f.n_instructions()) if f.instruction_id(k) not in _NON_OPS)


def _io(f: ca.Function, inputs: bool) -> list[dict]:
    n = f.n_in() if inputs else f.n_out()
    name = f.name_in if inputs else f.name_out
    size = f.nnz_in if inputs else f.nnz_out
    return [{"name": name(k), "size": int(size(k))} for k in range(n)]


def _work_sizes(header: str, name: str) -> dict[str, int]:
    """The work-array sizes the generated C declares (``NAME_SZ_ARG`` ... macros)."""
    sizes = {}
    for key in ("ARG", "RES", "IW", "W"):
        match = re.search(rf"#define {name}_SZ_{key} (\d+)", header)
        sizes[f"sz_{key.lower()}"] = int(match.group(1)) if match else -1
    return sizes


def manifest(model: Model, functions: list[ca.Function], precision: str,
             files: dict[str, bytes]) -> dict:
    """What was generated, for whom, by which versions, with sizes and operation counts.

    Work sizes are those of the generated C (SX code keeps its temporaries on the stack,
    so its ``w`` array is empty); operations count the arithmetic instructions.
    """
    header = files[f"{SOURCE}.h"].decode()
    return {
        "model": {"name": model.name, "kind": model.structure.kind, "links": model.n,
                  "sha256": model.digest()},
        "versions": versions(),
        "precision": precision,
        "controller_parameters": [b.name for b in layout.controller_params(model.n).blocks],
        "functions": [{
            "name": f.name(),
            "inputs": _io(f, True),
            "outputs": _io(f, False),
            "work": _work_sizes(header, f.name()),
            "operations": _operation_count(f),
        } for f in functions],
        "embedded_controller": _footprint(model.n, precision),
        "files": {name: hashlib.sha256(data).hexdigest() for name, data in sorted(files.items())},
    }


def _footprint(n: int, precision: str) -> dict:
    """Bytes the embedded controller step needs besides its arguments, per operator method.

    Sizes are those of the operators the default ``[operator]`` settings build (order N of
    the rational methods); a filter keeps its states (modal form) per joint, a
    Grünwald–Letnikov window of L samples a ring buffer of L - 1 inputs per joint, gl-soe
    (λ = 0.5, default tolerance, dt = 1 ms, for the horizons named) its W - 1 exact inputs
    and M exponential states per joint whatever the length of the run, and full-memory GL
    the whole run's inputs, future history terms and FFT work (block convolution).
    """
    size = 8 if precision == "double" else 4
    spec = OperatorSpec()
    per_operator = {m: {"states": op.memory_rows, "memory": n * op.memory_rows * size,
                        "coefficients": op.coefficients.size * size}
                    for m, op in footprint_operators().items()}
    full = {f"{T:g} s": {"samples": round(T / 1e-3) + 1, "memory": block_memory_reals(
        round(T / 1e-3) + 1, n, GL_BLOCK) * size, "coefficients": (round(T / 1e-3) + 1) * size}
        for T in (10.0, 1e3)}
    return {
        "step": "fj_controller_exact / fj_controller_filtered: no heap, no static state",
        "order": spec.order,
        "per_operator_bytes": per_operator,
        "gl_window_bytes": {"memory": f"{n * size} * (L - 1)", "coefficients": f"{size} * L"},
        "gl_full_bytes_at_dt_1ms": full,
        "derivative_filter_state_bytes": n * size,
        "controller_parameters_bytes": layout.controller_params(n).size * size,
    }


def _config_header(model: Model, precision: str) -> bytes:
    lines = [
        "/* Sizes and the C ABI of the generated model, for the fracjoint C harness.",
        " * Generated by `fracjoint generate` from fracjoint.derive.layout and",
        " * fracjoint.codegen.abi; do not edit. */",
        "#ifndef FJ_CONFIG_H", "#define FJ_CONFIG_H", "", '#include "fj_model.h"', "",
        f"#define FJ_PRECISION_{precision.upper()} 1", *c_declarations(model.structure), "",
        "#endif", ""]
    return "\n".join(lines).encode()


_README = b"""# generated/

C sources generated by `fracjoint generate` for the default model
(`derive/models/two_link_paper.toml`): `fj_model.c`/`fj_model.h` (CasADi's code generator),
`fj_config.h` and `manifest.json`. Never edit these files by hand: change the model or the
derivation and run `fracjoint generate`; `fracjoint generate --check` tells whether they are
current.
"""
_INIT = b'"""C sources generated by `fracjoint generate` (package data; never edit by hand)."""\n'


def render(model: Model, precision: str = "double") -> dict[str, bytes]:
    """The generated files (name -> bytes) for ``model``."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}")
    functions = model_functions(model.structure)
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{SOURCE}.c", {"with_header": True, "casadi_real": precision,
                                               "casadi_int": "long long int"})
        for f in functions:
            cg.add(f)
        cg.generate(tmp + os.sep)
        files = {name: (Path(tmp) / name).read_bytes() for name in (f"{SOURCE}.c", f"{SOURCE}.h")}
    files["fj_config.h"] = _config_header(model, precision)
    files["README.md"] = _README
    files["__init__.py"] = _INIT
    files["manifest.json"] = (json.dumps(manifest(model, functions, precision, files), indent=2)
                              + "\n").encode()
    return files


@dataclass(frozen=True)
class CheckResult:
    stale: list[str]  # files that differ, are missing or are extra
    generated_by: dict  # versions recorded in the existing manifest
    current: dict  # versions of this installation


def write_atomic_dir(out: Path, files: dict[str, bytes]) -> None:
    """Write ``files`` into a fresh folder beside ``out`` and swap it into place."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.new-", dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp's 0700 would otherwise stick to the output
    try:
        for name, data in files.items():
            (tmp / name).write_bytes(data)
        old = None
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.replace(out, old / out.name)
        os.replace(tmp, out)
        if old is not None:
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def generate(model: Model, out: Path, precision: str = "double") -> dict[str, bytes]:
    """Generate the sources of ``model`` into ``out`` (atomically)."""
    files = render(model, precision)
    write_atomic_dir(Path(out), files)
    return files


def check(model: Model, out: Path, precision: str = "double") -> CheckResult:
    """Compare ``out`` with freshly generated sources, without touching ``out``."""
    out = Path(out)
    with tempfile.TemporaryDirectory() as tmp:
        fresh = Path(tmp) / "fresh"
        generate(model, fresh, precision)
        names = {p.name for p in fresh.iterdir()} | (  # files only: __pycache__ is not ours
            {p.name for p in out.iterdir() if p.is_file()} if out.is_dir() else set())
        stale = sorted(name for name in names
                       if not (out / name).is_file() or not (fresh / name).is_file()
                       or not filecmp.cmp(out / name, fresh / name, shallow=False))
    recorded = {}
    if (out / "manifest.json").is_file():
        try:
            recorded = json.loads((out / "manifest.json").read_text()).get("versions", {})
        except json.JSONDecodeError:
            recorded = {}
    return CheckResult(stale=stale, generated_by=recorded, current=versions())
