"""Output files written atomically: a reader never sees a half-written file."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from fracjoint.derive.errors import InputError

_UMASK = os.umask(0o022)
os.umask(_UMASK)  # read once (umask can only be read by setting it)
FILE_MODE = 0o666 & ~_UMASK  # what open() gives a new file: mkstemp's 0600 is replaced by it


def check_output(path: str | Path, flag: str = "--out", file: bool = False) -> Path:
    """``path`` as an output folder (or, with ``file``, an output file) that can be written,
    else an :class:`InputError` naming ``flag``; nothing is created or changed."""
    path = Path(path)
    target = path.parent if file else path
    if file and path.is_dir():
        raise InputError(None, flag, "a file name, not a folder", str(path))
    probe = target
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise InputError(None, flag, f"a folder, and {probe} is a file", str(path))
    try:  # the real test: can a folder be made here (access() cannot tell for root or /proc)
        tempfile.TemporaryDirectory(prefix=".fracjoint-", dir=probe).cleanup()
    except OSError as exc:
        raise InputError(None, flag, f"a folder it can write (none can be made in {probe}: "
                         f"{exc.strerror})", str(path)) from None
    return path


def write_atomic(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it into place
    (with the mode a plainly created file gets under the user's umask)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_csv(path: Path, columns: dict[str, np.ndarray]) -> None:
    """A CSV with a header row, full double precision."""
    data = np.column_stack([np.asarray(v, dtype=float) for v in columns.values()])
    write_atomic(path, lambda tmp: np.savetxt(tmp, data, delimiter=",", fmt="%.17g",
                                              header=",".join(columns), comments=""))


def write_text(path: Path, text: str) -> None:
    write_atomic(path, lambda tmp: tmp.write_text(text))


def write_json(path: Path, obj: object) -> None:
    write_text(path, json.dumps(obj, indent=2) + "\n")


def save_figure(path: Path, fig) -> None:
    """Save a matplotlib figure as PNG atomically and close it; the image is cropped to what
    is drawn (with a small margin), so no axis label is ever cut off at an edge."""
    import matplotlib.pyplot as plt  # here, not at import: matplotlib costs half a second

    write_atomic(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110,
                                               bbox_inches="tight", pad_inches=0.1))
    plt.close(fig)


def toml_text(table: dict, header: str = "") -> str:
    """A nested table of strings, numbers, booleans and lists as TOML (what scenarios hold).

    Floats keep full precision (``repr``), so a written scenario reads back identically.
    """
    lines = [f"# {line}" for line in header.splitlines()]

    def value(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, int | float | np.integer | np.floating):
            return repr(float(v)) if isinstance(v, float | np.floating) else str(int(v))
        if isinstance(v, list | tuple | np.ndarray):
            return "[" + ", ".join(value(x) for x in v) + "]"
        raise TypeError(f"cannot write {type(v).__name__} as TOML")

    def emit(prefix: str, node: dict) -> None:
        leaves = {k: v for k, v in node.items() if not isinstance(v, dict)}
        if prefix:
            lines.extend(["", f"[{prefix}]"])
        lines.extend(f"{k} = {value(v)}" for k, v in leaves.items())
        for k, v in node.items():
            if isinstance(v, dict):
                emit(f"{prefix}.{k}" if prefix else k, v)

    emit("", table)
    return "\n".join(lines).lstrip("\n") + "\n"
