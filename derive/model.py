"""Robot model files: an n-link planar serial chain of revolute joints with DC-motor actuators.

A model file (TOML) has a ``name``, a scalar ``gravity`` (acting along -y) and two tables of
per-joint lists, ``[links]`` (l, lc, m, I) and ``[actuators]`` (Jm, Bm, K, km, R, L, kb, v_max);
see ``models/two_link_paper.toml``. :func:`load_model` validates everything and raises
:class:`~fracjoint.derive.errors.InputError` naming the file and key on the first problem.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from .errors import InputError
from .layout import plant_params
from .tomlfile import check_keys, number, number_list, read_toml

DEFAULT_MODEL = "two_link_paper"

# Per-joint keys and the rule each value obeys.
LINK_KEYS = {"l": "positive", "lc": "nonnegative", "m": "positive", "I": "positive"}
ACTUATOR_KEYS = {
    "Jm": "positive",
    "Bm": "nonnegative",
    "K": "positive",
    "km": "positive",
    "R": "positive",
    "L": "positive",
    "kb": "nonnegative",
    "v_max": "positive",
}


@dataclass(frozen=True)
class Model:
    """Validated model parameters; every per-joint field is a tuple of length ``n``."""

    name: str
    gravity: float
    l: tuple[float, ...]
    lc: tuple[float, ...]
    m: tuple[float, ...]
    I: tuple[float, ...]
    Jm: tuple[float, ...]
    Bm: tuple[float, ...]
    K: tuple[float, ...]
    km: tuple[float, ...]
    R: tuple[float, ...]
    L: tuple[float, ...]
    kb: tuple[float, ...]
    v_max: tuple[float, ...]
    source: str = ""

    @property
    def n(self) -> int:
        """Number of links (and joints)."""
        return len(self.l)

    def params(self) -> np.ndarray:
        """The plant parameter vector p (layout :func:`~fracjoint.derive.layout.plant_params`)."""
        layout = plant_params(self.n)
        return layout.pack({b.name: getattr(self, b.name) for b in layout.blocks})

    def replace(self, **changes: object) -> Model:
        """A copy with some fields changed (values as tuples or arrays), e.g. ``Bm=(0, 0)``."""
        data = {f.name: getattr(self, f.name) for f in fields(self)}
        data.update({k: tuple(float(x) for x in v) if k in _PER_JOINT else v
                     for k, v in changes.items()})
        return Model(**data)

    def digest(self) -> str:
        """SHA-256 of the parameter values and name (stable across runs and platforms)."""
        text = repr([(f.name, getattr(self, f.name)) for f in fields(self) if f.name != "source"])
        return hashlib.sha256(text.encode()).hexdigest()


_PER_JOINT = set(LINK_KEYS) | set(ACTUATOR_KEYS)


def packaged_model_path(name: str = DEFAULT_MODEL) -> Path:
    """Path of a model file shipped with fracjoint (``two_link_paper``, ``three_link``)."""
    return Path(__file__).with_name("models") / f"{name}.toml"


def load_model(path: str | Path | None = None) -> Model:
    """Load and validate a model file (default: the paper's two-link robot)."""
    path = Path(path) if path is not None else packaged_model_path()
    return model_from_dict(read_toml(path), source=str(path))


def model_from_dict(data: dict, source: str = "<model>") -> Model:
    """Validate a parsed model table; see the module docstring for the schema."""
    top = check_keys(source, "", data, {"name", "gravity", "links", "actuators"})
    name = top["name"]
    if not isinstance(name, str) or not name:
        raise InputError(source, "name", "a non-empty string", name)
    gravity = number(source, "gravity", top["gravity"], "nonnegative")
    links = check_keys(source, "links", top["links"], set(LINK_KEYS))
    acts = check_keys(source, "actuators", top["actuators"], set(ACTUATOR_KEYS))

    l = links["l"]
    if not isinstance(l, list) or not l:
        raise InputError(source, "links.l", "a non-empty list of link lengths", l)
    n = len(l)
    values = {k: number_list(source, f"links.{k}", links[k], n, rule)
              for k, rule in LINK_KEYS.items()}
    values |= {k: number_list(source, f"actuators.{k}", acts[k], n, rule)
               for k, rule in ACTUATOR_KEYS.items()}
    for j, (lc, lj) in enumerate(zip(values["lc"], values["l"], strict=True)):
        if lc > lj:
            raise InputError(source, f"links.lc[{j}]", f"a value in [0, l[{j}]] = [0, {lj}]", lc)
    return Model(name=name, gravity=gravity, source=source, **values)
