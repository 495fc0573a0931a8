"""The one error type for bad user input (model files, scenarios, CLI values)."""

from __future__ import annotations

from pathlib import Path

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
        where = f"{self.source}: " if self.source else ""
        text = f"{where}{key}: expected {expected}"
        if got is not _UNSET:
            text += f", got {got!r}"
        super().__init__(text)
