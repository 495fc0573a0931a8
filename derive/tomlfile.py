"""Reading TOML input files and checking their values, with errors that name file and key."""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

from .errors import InputError

__all__ = ["check_keys", "is_finite", "is_positive", "number", "number_list", "read_toml",
           "tomllib"]


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a missing file or a syntax error is an :class:`InputError`."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise InputError(path, "(file)", "an existing TOML file") from None
    except IsADirectoryError:
        raise InputError(path, "(file)", "a TOML file, not a directory") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(path, "(syntax)", f"valid TOML ({exc})") from None


def check_keys(
    source: object, prefix: str, table: object, required: set[str], optional: set[str] = frozenset()
) -> Mapping[str, Any]:
    """Check that ``table`` is a table holding all ``required`` keys and nothing unknown."""
    where = prefix or "(top level)"
    if not isinstance(table, Mapping):
        raise InputError(source, where, "a table", table)
    missing = sorted(required - table.keys())
    if missing:
        raise InputError(source, _join(prefix, missing[0]), "this key to be present (missing)")
    unknown = sorted(table.keys() - required - optional)
    if unknown:
        allowed = ", ".join(sorted(required | optional))
        raise InputError(source, _join(prefix, unknown[0]), f"a known key (one of {allowed})")
    return table


def is_finite(v: object) -> bool:
    """Whether ``v`` is a finite TOML number (an integer or a float, not a boolean)."""
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def is_positive(v: object) -> bool:
    """Whether ``v`` is a finite positive TOML number."""
    return is_finite(v) and v > 0


def number(source: object, key: str, value: object, rule: str = "any") -> float:
    """A finite real number (bool excluded) obeying ``rule``: any, positive or nonnegative."""
    ok_type = isinstance(value, int | float) and not isinstance(value, bool)
    test = _RULES[rule]
    if not ok_type or not math.isfinite(value) or not test[0](value):
        raise InputError(source, key, f"a finite {test[1]}number", value)
    return float(value)


def number_list(source: object, key: str, value: object, length: int, rule: str = "any") -> tuple:
    """A list of exactly ``length`` numbers, each obeying ``rule``."""
    if not isinstance(value, list) or len(value) != length:
        kind = _RULES[rule][1]
        raise InputError(source, key, f"a list of {length} finite {kind}numbers", value)
    return tuple(number(source, f"{key}[{k}]", v, rule) for k, v in enumerate(value))


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


_RULES: dict[str, tuple[Callable[[float], bool], str]] = {
    "any": (lambda v: True, ""),
    "positive": (lambda v: v > 0, "positive "),
    "nonnegative": (lambda v: v >= 0, "nonnegative "),
}
