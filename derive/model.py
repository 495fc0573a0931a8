"""Robot model files: a serial chain of revolute joints with DC-motor actuators.

Two kinds of file (TOML), told apart by their keys; both have a ``name`` and an
``[actuators]`` table (Jm, Bm, K, km, R, L, kb, v_max per joint):

- **planar** (``models/two_link_paper.toml``): a scalar ``gravity`` (acting along -y) and a
  ``[links]`` table of per-joint lists l, lc, m, I;
- **spatial**: ``urdf`` (a path relative to the TOML), ``base`` and ``tip`` link names and a
  ``gravity`` vector; the links' inertias, masses, centres of mass and joint placements come
  from the URDF (:mod:`.urdf`), and each actuator value may be one number for all joints.

:func:`load_model` validates everything and raises
:class:`~fracjoint.derive.errors.InputError` naming the file and key on the first problem.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from .chain import Inertial, SerialChain
from .errors import InputError
from .layout import Structure, plant_params
from .tomlfile import check_keys, number, number_list, read_toml
from .urdf import load_chain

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
@dataclass(frozen=True, kw_only=True)
class _Actuated:
    """What every model has: a name, the per-joint actuator data and where it came from."""

    name: str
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
        """Number of joints (and links)."""
        return len(self.Jm)

    def params(self) -> np.ndarray:
        """The plant parameter vector p (layout :func:`~fracjoint.derive.layout.plant_params`)."""
        layout = plant_params(self.structure)
        return layout.pack(self._blocks())

    def _blocks(self) -> dict:
        return {k: getattr(self, k) for k in ACTUATOR_KEYS}

    def replace(self, **changes: object) -> _Actuated:
        """A copy with some fields changed (values as tuples or arrays), e.g. ``Bm=(0, 0)``."""
        return replace(self, **{k: tuple(float(x) for x in np.ravel(v)) if k in self._per_joint
                                else v for k, v in changes.items()})

    def digest(self) -> str:
        """SHA-256 of the parameter values and name (stable across runs and platforms)."""
        text = repr([(f.name, getattr(self, f.name)) for f in fields(self) if f.name != "source"])
        return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True, kw_only=True)
class Model(_Actuated):
    """A planar chain; every per-joint field is a tuple of length ``n``."""

    gravity: float
    l: tuple[float, ...]
    lc: tuple[float, ...]
    m: tuple[float, ...]
    I: tuple[float, ...]

    _per_joint = frozenset(LINK_KEYS) | frozenset(ACTUATOR_KEYS)

    @property
    def structure(self) -> Structure:
        return Structure("planar", self.n)

    def kinematics(self) -> tuple:
        """What the forward kinematics depends on (models equal here share references)."""
        return self.structure, self.l

    def _blocks(self) -> dict:
        return super()._blocks() | {k: getattr(self, k) for k in ("gravity", *LINK_KEYS)}


@dataclass(frozen=True, kw_only=True)
class SpatialModel(_Actuated):
    """A spatial chain read from a URDF: the reduced :class:`~.chain.SerialChain` and gravity."""

    gravity: tuple[float, float, float]
    chain: SerialChain
    urdf: str = ""

    _per_joint = frozenset(ACTUATOR_KEYS)

    @property
    def structure(self) -> Structure:
        return Structure("spatial", self.n)

    def kinematics(self) -> tuple:
        """What the forward kinematics depends on (models equal here share references)."""
        return (self.structure, tuple((j.placement, j.axis) for j in self.chain.joints),
                self.chain.tip)

    def _blocks(self) -> dict:
        c = self.chain.aligned()
        bodies = [j.body.at_origin() for j in c.joints]
        return super()._blocks() | {
            "gravity": self.gravity,
            "xyz": [x for j in c.joints for x in j.placement.xyz],
            "rot": [x for j in c.joints for x in j.placement.rotation],
            "m": [m for m, _, _ in bodies],
            "mc": [x for _, mc, _ in bodies for x in mc],
            "inertia": [x for _, _, inertia in bodies for x in inertia],
            "tip_xyz": c.tip.xyz, "tip_rot": c.tip.rotation,
        }

    def scaled_bodies(self, mass: float = 1.0, inertia: float = 1.0) -> SpatialModel:
        """Every body's mass and inertia tensor multiplied (a payload or manufacturing change)."""
        joints = tuple(replace(j, body=Inertial(j.body.mass * mass, j.body.com,
                                                tuple(x * inertia for x in j.body.inertia)))
                       for j in self.chain.joints)
        return replace(self, chain=replace(self.chain, joints=joints))


def packaged_model_path(name: str = DEFAULT_MODEL) -> Path:
    """Path of a model file shipped with fracjoint (``two_link_paper``, ``three_link``)."""
    return Path(__file__).with_name("models") / f"{name}.toml"


def load_model(path: str | Path | None = None) -> Model | SpatialModel:
    """Load and validate a model file (default: the paper's two-link robot)."""
    path = Path(path) if path is not None else packaged_model_path()
    return model_from_dict(read_toml(path), source=str(path), base=path.parent)


def model_from_dict(data: dict, source: str = "<model>", base: Path | None = None
                    ) -> Model | SpatialModel:
    """Validate a parsed model table; see the module docstring for the schema.

    ``base`` is the folder a spatial model's ``urdf`` path is relative to.
    """
    if isinstance(data, dict) and "urdf" in data:
        return _spatial_from_dict(data, source, base or Path("."))
    top = check_keys(source, "", data, {"name", "gravity", "links", "actuators"})
    name = _name(source, top)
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


def _name(source: str, top: dict) -> str:
    name = top["name"]
    if not isinstance(name, str) or not name:
        raise InputError(source, "name", "a non-empty string", name)
    return name


def _spatial_from_dict(data: dict, source: str, base: Path) -> SpatialModel:
    top = check_keys(source, "", data, {"name", "urdf", "base", "tip", "gravity", "actuators"})
    name = _name(source, top)
    for key in ("urdf", "base", "tip"):
        if not isinstance(top[key], str) or not top[key]:
            raise InputError(source, key, "a non-empty string", top[key])
    gravity = number_list(source, "gravity", top["gravity"], 3)
    urdf = (base / top["urdf"]).resolve()
    chain = load_chain(urdf, top["base"], top["tip"])
    acts = check_keys(source, "actuators", top["actuators"], set(ACTUATOR_KEYS))
    values = {}
    for k, rule in ACTUATOR_KEYS.items():
        v = acts[k]
        values[k] = (number_list(source, f"actuators.{k}", v, chain.n, rule) if isinstance(v, list)
                     else (number(source, f"actuators.{k}", v, rule),) * chain.n)
    return SpatialModel(name=name, gravity=gravity, chain=chain, urdf=str(urdf), source=source,
                        **values)
