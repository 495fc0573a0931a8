"""`fracjoint build`: compile generated sources and the C harness with the system compiler.

Gives a shared library for the ``compiled`` simulation backend, whose file name carries a
content hash of everything that went into it (so a rebuilt library is never confused with
a stale one already loaded), and the standalone ``fracjoint_sim`` executable.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from functools import cache
from pathlib import Path

import casadi as ca

from fracjoint.derive.errors import EnvironmentFailure, InputError
from fracjoint.derive.layout import Structure, as_structure

HARNESS_DIR = Path(__file__).with_name("c")
HARNESS = ("fj_operator.c", "fj_closed_loop.c")
MAIN = "fj_sim_main.c"
GENERATED = ("fj_model.c", "fj_model.h", "fj_config.h")
# ISO C and no floating-point contraction (clang contracts by default): the same results
# whatever the vector units and the compiler.
STRICT = ["-std=c99", "-ffp-contract=off", "-Wall", "-Wextra", "-Werror", "-pedantic"]
PORTABLE = ["-O2"]  # code that leaves this machine (FMU binaries)
# Builds for this machine (the cache): its vector units too. ISO C keeps floating-point
# contraction off, so results equal the portable build's bit for bit.
OPTIMIZE = [*PORTABLE, "-march=native"]
# Very large generated functions (a 7-joint robot's RK4 step and its Jacobian, 9 MB of C):
# -O2 took six minutes to compile them here, -O1 one, for code that runs 25% slower.
QUICK = ["-O1"]
SANITIZE = ["-O1", "-g", "-fno-omit-frame-pointer", "-fsanitize=address,undefined",
            "-fno-sanitize-recover=all"]


@dataclass(frozen=True)
class Build:
    """A finished build, described by ``build.json`` beside its files."""

    library: str
    executable: str
    digest: str
    links: int
    precision: str
    sanitize: bool
    compiler: str
    model_sha256: str
    kind: str = "planar"  # the chain structure is (kind, links)

    @property
    def structure(self) -> Structure:
        return Structure(self.kind, self.links)

    @property
    def folder(self) -> Path:
        return Path(self.library).parent


def cache_dir() -> Path:
    """Where builds go by default: $FRACJOINT_CACHE, else ~/.cache/fracjoint/build."""
    root = os.environ.get("FRACJOINT_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "fracjoint" / "build"


INSTALL_CC = "install one (e.g. apt-get install gcc) or set CC to a C compiler"


def compiler() -> str:
    """The C compiler: $CC when set (it must exist), else cc or gcc on PATH."""
    named = os.environ.get("CC")
    if named:
        path = shutil.which(named)
        if path is None:
            raise EnvironmentFailure(f"the C compiler CC={named!r} was not found",
                                     "set CC to an installed compiler, or unset it to use cc")
        return path
    for name in ("cc", "gcc"):
        path = shutil.which(name)
        if path:
            return path
    raise EnvironmentFailure("no C compiler (cc or gcc) on PATH", INSTALL_CC)


def _manifest(generated: Path) -> dict:
    path = generated / "manifest.json"
    missing = [name for name in (*GENERATED, "manifest.json") if not (generated / name).is_file()]
    if missing:
        raise InputError(generated, missing[0], "the output of `fracjoint generate` "
                         "(run it first, or pass --generated DIR)")
    return json.loads(path.read_text())


@cache
def machine_target() -> str:
    """What ``-march=native`` means here (the processor's feature flags), for cache keys:
    a cache shared between machines never hands one a library built for another."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return f"{platform.machine()} {platform.processor()}"


def toolchain(cc: str, flags: Sequence[str]) -> str:
    """The compiler's version, the flags and (for native builds) the target: what a cached
    library's content hash covers besides its sources."""
    version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout
    native = machine_target() if "-march=native" in flags else ""
    return "\n".join([version, " ".join(flags), native])


def build_digest(generated: Path, sanitize: bool = False) -> str:
    """The content hash :func:`build` names a build of ``generated`` by."""
    flags = STRICT + (SANITIZE if sanitize else OPTIMIZE)
    h = hashlib.sha256(toolchain(compiler(), flags).encode())
    for path in [Path(generated) / name for name in GENERATED] + [
            HARNESS_DIR / name for name in (*HARNESS, MAIN, "fj_operator.h", "fj_closed_loop.h")]:
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def build(generated: Path, out: Path | None = None, sanitize: bool = False) -> Build:
    """Compile ``generated`` with the harness into ``out`` (default: the cache)."""
    generated = Path(generated)
    manifest = _manifest(generated)
    cc = compiler()
    version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout
    flags = STRICT + (SANITIZE if sanitize else OPTIMIZE)
    digest = build_digest(generated, sanitize)
    out = Path(out) if out is not None else cache_dir() / digest
    out.mkdir(parents=True, exist_ok=True)
    library = out / f"libfracjoint-{digest}.so"
    executable = out / "fracjoint_sim"

    with tempfile.TemporaryDirectory(dir=out) as tmp:
        tmp = Path(tmp)
        include = ["-I", str(generated), "-I", str(HARNESS_DIR)]
        objects = []
        for src, extra in [(generated / "fj_model.c", ["-Wno-unused-parameter"])] + \
                [(HARNESS_DIR / name, []) for name in HARNESS]:
            obj = tmp / (src.stem + ".o")
            _run([cc, *flags, *extra, "-fPIC", *include, "-c", str(src), "-o", str(obj)])
            objects.append(str(obj))
        main_obj = tmp / "fj_sim_main.o"
        _run([cc, *flags, *include, "-c", str(HARNESS_DIR / MAIN), "-o", str(main_obj)])
        lib_flags = ["-shared"] + (["-fsanitize=address,undefined"] if sanitize else [])
        _run([cc, *lib_flags, "-o", str(tmp / library.name), *objects, "-lm"])
        _run([cc, *flags, "-o", str(tmp / executable.name), *objects, str(main_obj), "-lm"])
        os.replace(tmp / library.name, library)
        os.replace(tmp / executable.name, executable)
    result = Build(library=str(library), executable=str(executable), digest=digest,
                   links=int(manifest["model"]["links"]),
                   kind=manifest["model"].get("kind", "planar"), precision=manifest["precision"],
                   sanitize=sanitize, compiler=version.splitlines()[0] if version else cc,
                   model_sha256=manifest["model"]["sha256"])
    (out / "build.json").write_text(json.dumps(asdict(result), indent=2) + "\n")
    return result


def compile_functions(functions: Sequence[ca.Function], name: str,
                      optimize: Sequence[str] = OPTIMIZE) -> Path:
    """One shared library with the C of CasADi ``functions`` (load with ``casadi.external``).

    Generated with CasADi's code generator, compiled with the strict flags and ``optimize``
    (:data:`QUICK` for very large functions), and cached under a content hash of the source,
    the compiler and the flags, so a second call is free.
    """
    cc = compiler()
    flags = [*STRICT, "-Wno-unused-parameter", *optimize, "-fPIC", "-shared"]
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        for f in functions:
            cg.add(f)
        cg.generate(tmp + os.sep)
        source = (Path(tmp) / f"{name}.c").read_bytes()
    digest = hashlib.sha256(source + toolchain(cc, flags).encode()).hexdigest()
    folder = cache_dir() / "functions"
    library = folder / f"lib{name}-{digest[:16]}.so"
    if library.is_file():
        return library
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        src = Path(tmp) / f"{name}.c"
        src.write_bytes(source)
        _run([cc, *flags, str(src), "-o", str(Path(tmp) / library.name), "-lm"])
        os.replace(Path(tmp) / library.name, library)
    return library


def compiled_with_jacobian(f: ca.Function, optimize: Sequence[str] = OPTIMIZE) -> ca.Function:
    """``f`` as compiled C (:func:`compile_functions`) with its Jacobian beside it, named
    ``jac_<name>`` where CasADi's derivatives of the loaded function look for it."""
    name, jac = f.name(), f.jacobian()
    args = jac.sx_in() if jac.is_a("SXFunction") else jac.mx_in()
    jac = ca.Function(f"jac_{name}", args, jac.call(args), jac.name_in(), jac.name_out())
    return ca.external(name, str(compile_functions([f, jac], name, optimize)))


def _run(cmd: list[str]) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        what = cmd[-3] if "-c" in cmd else cmd[-1]
        raise EnvironmentFailure(f"the C compiler {cmd[0]} failed on {what}",
                                 "check the compiler installation (and CC); if the generated "
                                 "sources were edited, regenerate them with fracjoint generate",
                                 proc.stderr.strip()[-2000:])


def find_build(structure: Structure | int, root: Path | None = None) -> Build | None:
    """The newest double-precision, unsanitised build for a structure under ``root``."""
    structure = as_structure(structure)
    root = Path(root) if root is not None else cache_dir()
    found = []
    for path in root.glob("*/build.json") if root.is_dir() else []:
        try:
            b = Build(**json.loads(path.read_text()))
        except (json.JSONDecodeError, TypeError):
            continue
        if (b.structure == structure and b.precision == "double" and not b.sanitize
                and Path(b.library).is_file()):
            found.append((path.stat().st_mtime, b))
    return max(found, key=lambda item: item[0])[1] if found else None
