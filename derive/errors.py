"""The two error types the command line turns into exit codes.

:class:`InputError` is bad user input (exit 2): a model file, a scenario, a CLI value.
:class:`EnvironmentFailure` is a machine that cannot do the job (exit 3): no C compiler, a
compiler that rejects the generated code, a missing optional extra.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from types import ModuleType

_UNSET = object()


class InputError(Exception):
    """Bad input, reported with the file, the offending key and what was expected.

    The CLI turns it into exit code 2 and prints ``str(error)``, never a traceback.
    """

    def __init__(self, source: str | Path | None, key: str, expected: str, got: object = _UNSET):
        self.source = str(source) if source is not None else None
        self.key = key
        self.expected = expected
        self.got = got
        where = f"{_shown(self.source)}: " if self.source else ""
        text = f"{where}{_shown(key)}: expected {expected}"
        if got is not _UNSET:
            text += f", got {got!r}"
        super().__init__(text)


def _shown(text: str) -> str:
    """A name as the message shows it: quoted when it holds a newline or another control
    character, so that the message stays one line."""
    return text if text.isprintable() else repr(text)


class EnvironmentFailure(Exception):
    """Something the machine lacks: what is missing and how to get it (exit code 3)."""

    def __init__(self, missing: str, remedy: str, detail: str = ""):
        self.missing, self.remedy, self.detail = missing, remedy, detail
        text = f"{missing}; {remedy}"
        if detail:
            text += f"\n{detail}"
        super().__init__(text)


def require(module: str, extra: str) -> ModuleType:
    """Import an optional dependency, or fail naming the extra that installs it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise EnvironmentFailure(f"the optional package '{module}' is not installed",
                                 f"install it with: pip install 'fracjoint[{extra}]'") from None
