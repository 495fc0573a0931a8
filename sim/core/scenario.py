"""Scenario files: what to simulate (model, trajectory, controller, operator, horizon).

The schema is in docs/design.md; every key is optional and defaults to the packaged ``paper``
scenario (``scenarios/paper.toml``). ``--set dotted.key=value`` overrides one key (the value
is read as TOML, or as a bare string). Validation raises :class:`InputError` naming the
file, the dotted key and what was expected.
"""

from __future__ import annotations

import copy
import difflib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from fracjoint.derive.errors import InputError
from fracjoint.derive.kinematics import (
    Circle,
    JointPath,
    JointReference,
    Trajectory,
    check_reachable,
    joint_reference,
)
from fracjoint.derive.layout import PLANT_BLOCKS
from fracjoint.derive.methods import KEY_RULES, METHODS
from fracjoint.derive.model import Model, SpatialModel, load_model, packaged_model_path
from fracjoint.derive.operators import OperatorSpec
from fracjoint.derive.tomlfile import is_finite as _finite
from fracjoint.derive.tomlfile import is_positive as _pos
from fracjoint.derive.tomlfile import read_toml, tomllib

PAPER_SCENARIO = Path(__file__).parents[1] / "scenarios" / "paper.toml"


def _defaults() -> dict[str, Any]:
    return read_toml(PAPER_SCENARIO)


# Leaf rules: name -> (check(value) -> bool, what is expected).
def _gain(v: object) -> bool:
    return _pos(v) or (isinstance(v, list) and len(v) > 0 and all(_pos(x) for x in v))


def _angles(v: object) -> bool:
    return _finite(v) or (isinstance(v, list) and len(v) > 0 and all(map(_finite, v)))


def _vector(sizes: tuple[int, ...]):
    return lambda v: isinstance(v, list) and len(v) in sizes and all(map(_finite, v))


def _choice(*options: object):
    return (lambda v: v in options), "one of " + ", ".join(repr(o) for o in options)


RULES: dict[str, dict[str, tuple]] = {
    "model": {"file": (lambda v: isinstance(v, str) and v != "", "a model file path or name")},
    "model.scale": {k: (_pos, "a finite positive factor on the model file's value")
                    for k in ("gravity", *PLANT_BLOCKS, "inertia")},
    "trajectory": {
        "kind": _choice("circle", "joint"),
        "center": (_vector((2, 3)), "a list of 2 (planar) or 3 (spatial) finite numbers (m)"),
        "radius": (_pos, "a finite positive radius (m)"),
        "period": (_pos, "a finite positive period (s)"),
        "elbow": _choice(1, -1),
        "normal": (lambda v: _vector((3,))(v) and any(v), "a nonzero list of 3 finite numbers"),
        "rest": (_angles, "a finite angle (rad) or a list of them, one per joint"),
        "q0": (_angles, "a finite angle (rad) or a list of them, one per joint"),
        "amplitude": (_angles, "a finite angle (rad) or a list of them, one per joint"),
    },
    "controller": {
        "kind": _choice("fractional", "integer"),
        "Kp": (_gain, "a finite positive number or a list of them, one per joint"),
        "Ki": (_gain, "a finite positive number or a list of them, one per joint"),
        "K1": (_gain, "a finite positive number or a list of them, one per joint"),
        "lambda1": (lambda v: _finite(v) and 0 < v <= 1, "an order in (0, 1]"),
        "lambda2": (lambda v: _finite(v) and 0 < v <= 1, "an order in (0, 1]"),
        "v_max": (_gain, "a finite positive voltage (V) or one per joint"),
        "accel": _choice("exact", "filtered"),
        "accel_tau": (_pos, "a finite positive time constant (s)"),
    },
    "controller.estimates": {k: (_gain, "a finite positive factor on the true value, or a "
                                  "list of them, one per joint")
                             for k in ("Jm", "Bm", "K", "km")},
    "operator": KEY_RULES,  # the registry's: the methods declare them
    "simulation": {"T": (_pos, "a finite positive horizon (s)"),
                   "record_every": (lambda v: isinstance(v, int) and not isinstance(v, bool)
                                    and 1 <= v <= 2**62, "an integer in [1, 2**62] (record "
                                    "every N-th sample)"),
                   "dt": (_pos, "a finite positive step (s)"),
                   "delay_steps": (lambda v: isinstance(v, int) and not isinstance(v, bool)
                                   and 0 <= v <= 100, "an integer number of samples in [0, 100] "
                                   "(the controller's computation delay)"),
                   "q0_offset": (lambda v: _finite(v) or (isinstance(v, list) and len(v) > 0
                                                         and all(map(_finite, v))),
                                 "a finite angle (rad) or a list of them, one per joint")},
    "robust": {"box": (lambda v: isinstance(v, list) and len(v) > 0
                       and all(isinstance(x, str) for x in v),
                       'a list of "KEY[+KEY...]=LO:HI" ranges'),
               "poses": (lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 1,
                         "an integer number of poses >= 1"),
               "phase_margin": (lambda v: _finite(v) and 0 <= v < 90,
                                "a phase-margin floor in [0, 90) degrees"),
               "disk_margin": (lambda v: _finite(v) and 0 <= v < 2,
                               "a disk-margin floor in [0, 2)"),
               "delay_margin": (lambda v: _finite(v) and v >= 0,
                                "a delay-margin floor >= 0 (s)"),
               "gain_margin": (lambda v: _finite(v) and v >= 1,
                               "a gain-margin floor >= 1 (a factor)")},
}
# v_max: the model's; horizon: T; rest: 0.5 rad; the joint path's keys: kind = "joint" only.
OPTIONAL = {"controller.v_max", "operator.horizon", "trajectory.normal", "trajectory.rest",
            "trajectory.q0", "trajectory.amplitude"}
KEYS = [f"{section}.{key}" for section, keys in RULES.items() for key in keys]


@dataclass(frozen=True)
class ControllerConfig:
    """Validated controller settings; per-joint values are arrays of length n."""

    kind: str
    Kp: np.ndarray
    Ki: np.ndarray
    K1: np.ndarray
    lambda1: float
    lambda2: float
    v_max: np.ndarray
    accel: str
    accel_tau: float
    estimates: dict[str, np.ndarray]

    @property
    def orders(self) -> tuple[float, float]:
        """(λ1, λ2) as used: 1 and 1 for the integer controller."""
        return (1.0, 1.0) if self.kind == "integer" else (self.lambda1, self.lambda2)


@dataclass(frozen=True)
class Scenario:
    """A validated scenario; ``table`` is the full merged TOML table it came from."""

    model: Model | SpatialModel
    trajectory: Trajectory
    elbow: int
    controller: ControllerConfig
    operator: OperatorSpec
    T: float
    dt: float
    q0_offset: np.ndarray
    source: str
    table: dict
    base: Path | None = None  # folder that relative model paths are resolved against
    rest: tuple[float, ...] | None = None  # rest posture of the numerical inverse kinematics
    delay_steps: int = 0  # samples between the controller's sample and its voltage's output

    @property
    def steps(self) -> int:
        """Number of RK4 steps; samples are steps + 1 (k = 0..steps)."""
        return round(self.T / self.dt)

    def updated(self, values: Mapping[str, Any]) -> Scenario:
        """This scenario with some dotted keys set (``{"controller.Kp": 0.2}``), validated."""
        table = copy.deepcopy(self.table)
        for key, value in values.items():
            set_key(table, key, value, self.source)
        return scenario_from_table(table, self.source, self.base)

    def on_plant(self, model_file: str | Path) -> Scenario:
        """The same controller on another robot: ``model_file`` (unscaled) is the plant, and
        the controller keeps its gains and its actuator values ĥ, so its estimates become ĥ
        over the new plant's values (how a design meets the robot it runs on)."""
        path = Path(model_file)
        name = str(path.resolve()) if path.is_file() else str(path)  # else a packaged name
        robot = _resolve_model(name, self.source, self.base)
        if robot.n != self.model.n:
            raise InputError(str(model_file), "actuators", f"{self.model.n} joints, as the "
                             f"design's model", robot.n)
        estimates = {f"controller.estimates.{p}": (
            self.controller.estimates[p] * np.asarray(getattr(self.model, p))
            / np.asarray(getattr(robot, p))).tolist() for p in self.controller.estimates}
        return self.updated({"model.file": name,
                             **{f"model.scale.{k}": 1.0 for k in RULES["model.scale"]},
                             **estimates})

    def reference(self, t, seed: tuple | None = None) -> JointReference:
        """The joint reference at times ``t`` with exact derivatives (and its tip targets),
        continuing from ``seed`` (a previous piece's ``seed``) when given."""
        try:
            return joint_reference(self.model, self.trajectory, t, elbow=self.elbow,
                                   q_rest=self.rest, seed=seed)
        except InputError as exc:  # a target the inverse kinematics cannot reach
            raise InputError(self.source, exc.key, exc.expected, exc.got) from None

    def value(self, key: str) -> Any:
        """The value of a dotted key in the merged table (None when it is not set)."""
        node: Any = self.table
        for part in key.split("."):
            node = node.get(part) if isinstance(node, dict) else None
        return node


def parse_assignment(text: str, source: str = "--set") -> tuple[str, Any]:
    """``dotted.key=value`` -> (key, value); the value is TOML, else a bare string."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise InputError(source, text, "KEY=VALUE with a dotted scenario key")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key, value


def set_key(table: dict, key: str, value: Any, source: str = "--set") -> None:
    """Set a dotted key in a nested table; the key must exist in the schema."""
    if key not in KEYS:
        raise InputError(source, key, "a scenario key" + key_hint(key))
    section, leaf = key.rsplit(".", 1)
    node = table
    for part in section.split("."):
        node = node.setdefault(part, {})
    node[leaf] = value


def key_hint(key: str) -> str:
    """A hint for an unknown key: the close matches, else the keys of its section."""

    close = difflib.get_close_matches(key, KEYS, n=3, cutoff=0.6)
    if close:
        return " (did you mean " + " or ".join(close) + "?)"
    section = key.rpartition(".")[0]
    same = [k for k in KEYS if k.rpartition(".")[0] == section]
    if same:
        return " (" + section + " has " + ", ".join(k.rpartition(".")[2] for k in same) + ")"
    return " (sections: " + ", ".join(dict.fromkeys(k.partition(".")[0] for k in KEYS)) + ")"


def load_scenario(path: str | Path | None = None, overrides: Iterable[str] = ()) -> Scenario:
    """Load a scenario file, merged over the packaged paper scenario, and validate it.

    Parameters
    ----------
    path : str or Path, optional
        The scenario TOML (default: the packaged paper scenario).
    overrides : iterable of str
        ``dotted.key=value`` assignments applied after the file (the value is TOML, else a
        bare string), as ``--set`` gives them.

    Returns
    -------
    Scenario
        The validated scenario; an :class:`InputError` names the file and key otherwise.
    """
    path = Path(path) if path is not None else PAPER_SCENARIO
    user = read_toml(path)
    source = str(path)
    _check_structure(user, source)
    table = _merge(_defaults(), user)
    overrides = list(overrides)
    for text in overrides:
        set_key(table, *parse_assignment(text))
    return scenario_from_table(table, source + (" (with --set)" if overrides else ""),
                               path.parent)


def scenario_from_table(table: dict, source: str, base: Path | None = None) -> Scenario:
    """Validate a full (merged) scenario table.

    Parameters
    ----------
    table : dict
        Every section and key (the defaults merged in).
    source : str
        What errors name as the file.
    base : Path, optional
        The folder relative model paths are resolved against.

    Returns
    -------
    Scenario
        The validated scenario.
    """
    _check_structure(table, source)
    for section, rules in RULES.items():
        node = _node(table, section)
        for key, (ok, expected) in rules.items():
            if f"{section}.{key}" in OPTIONAL and key not in node:
                continue
            if not ok(node[key]):
                raise InputError(source, f"{section}.{key}", expected, node[key])

    model = _scaled(_resolve_model(table["model"]["file"], source, base), table["model"]["scale"])
    n = model.n
    ctrl = table["controller"]
    ctrl.setdefault("v_max", list(model.v_max))
    per_joint = {key: _joint_values(source, f"controller.{key}", ctrl[key], n)
                 for key in ("Kp", "Ki", "K1", "v_max")}
    op = table["operator"]
    spec = OperatorSpec(method=op["method"], memory=float(op["memory"]),
                        band=(float(op["band"][0]), float(op["band"][1])), order=op["order"],
                        discretization=op["discretization"], tolerance=float(op["tolerance"]),
                        horizon=float(op["horizon"]) if "horizon" in op else None)
    sim = table["simulation"]
    offset = _joint_values(source, "simulation.q0_offset", sim["q0_offset"], n)
    if sim["T"] < sim["dt"]:
        raise InputError(source, "simulation.T", f"a horizon of at least one step dt = "
                         f"{sim['dt']}", sim["T"])
    method = METHODS[spec.method]
    if ctrl["kind"] == "fractional" and method.below_one:
        for key in ("lambda1", "lambda2"):
            if ctrl[key] >= 1:
                raise InputError(source, f"controller.{key}", f"an order below 1 for the "
                                 f"rational method {spec.method} (use kind = 'integer' for "
                                 "order 1)", ctrl[key])
    method.check(spec, sim["dt"], source)
    if ctrl["accel"] == "filtered" and ctrl["accel_tau"] < sim["dt"]:
        raise InputError(source, "controller.accel_tau", f"a time constant of at least one "
                         f"step dt = {sim['dt']}", ctrl["accel_tau"])

    trajectory, rest = _trajectory(table["trajectory"], model, source)

    controller = ControllerConfig(
        kind=ctrl["kind"], lambda1=float(ctrl["lambda1"]), lambda2=float(ctrl["lambda2"]),
        accel=ctrl["accel"], accel_tau=float(ctrl["accel_tau"]),
        estimates={k: _joint_values(source, f"controller.estimates.{k}", v, n)
                   for k, v in ctrl["estimates"].items()}, **per_joint)
    return Scenario(model=model, trajectory=trajectory, elbow=table["trajectory"]["elbow"],
                    rest=rest, controller=controller,
                    operator=spec, T=float(sim["T"]), dt=float(sim["dt"]),
                    q0_offset=offset, delay_steps=sim["delay_steps"],
                    source=source, table=table, base=base)


def _check_structure(table: dict, source: str) -> None:
    """Unknown sections and keys, and tables where values belong (or the reverse)."""
    sections = {s.split(".")[0] for s in RULES}
    for name, node in table.items():
        if name not in sections:
            raise InputError(source, name, "a scenario section (one of "
                             + ", ".join(sorted(sections)) + ")")
        if not isinstance(node, dict):
            raise InputError(source, name, "a table", node)
        for key, value in node.items():
            dotted = f"{name}.{key}"
            if dotted in RULES:
                if not isinstance(value, dict):
                    raise InputError(source, dotted, "a table", value)
                for leaf in value:
                    if leaf not in RULES[dotted]:
                        raise InputError(source, f"{dotted}.{leaf}", "a known key (one of "
                                         + ", ".join(RULES[dotted]) + ")")
            elif key not in RULES[name]:
                raise InputError(source, dotted, "a known key (one of "
                                 + ", ".join([*RULES[name], *(s.split(".", 1)[1] for s in RULES
                                              if s.startswith(name + "."))]) + ")")


def _joint_values(source: str, key: str, value: object, n: int) -> np.ndarray:
    """A (validated) number or list of n numbers under dotted ``key``, as n floats."""
    if isinstance(value, list) and len(value) != n:
        raise InputError(source, key, f"a number or a list of {n} (one per joint)", value)
    return np.broadcast_to(np.asarray(value, float), (n,)).copy()


def _per_joint(node: dict, key: str, n: int, source: str, default=None) -> tuple | None:
    """:func:`_joint_values` of the trajectory table's ``key`` as a tuple, or ``default``."""
    if key not in node:
        return default
    return tuple(_joint_values(source, f"trajectory.{key}", node[key], n).tolist())


def _trajectory(traj: dict, model, source: str) -> tuple[Trajectory, tuple | None]:
    """The reference path of the ``[trajectory]`` table, and the inverse kinematics' rest
    posture; a circle is checked against the model's workspace (planar) or its inverse
    kinematics (any chain) when the reference is computed."""
    n, d = model.n, model.structure.task_dim
    rest = _per_joint(traj, "rest", n, source)
    joint_keys = [k for k in ("q0", "amplitude") if k in traj]
    if traj["kind"] == "joint":
        return JointPath(q0=_per_joint(traj, "q0", n, source, (0.0,) * n),
                         amplitude=_per_joint(traj, "amplitude", n, source, (0.0,) * n),
                         period=float(traj["period"])), rest
    if joint_keys:
        raise InputError(source, f"trajectory.{joint_keys[0]}", "kind = 'joint' (a joint-space "
                         "path) for this key; a circle has center, radius, period")
    if n < d:
        raise InputError(source, "trajectory.kind", f"'joint' for a chain of {n} joints (a "
                         f"circle's tip position has {d} coordinates)", traj["kind"])
    if len(traj["center"]) != d:
        raise InputError(source, "trajectory.center", f"{d} coordinates for the "
                         f"{model.structure.kind} model '{model.name}'", traj["center"])
    if "normal" in traj and d != 3:
        raise InputError(source, "trajectory.normal", "a spatial model (a planar circle lies in "
                         "the plane of the chain)", traj["normal"])
    circle = Circle(center=tuple(float(c) for c in traj["center"]), radius=float(traj["radius"]),
                    period=float(traj["period"]),
                    normal=tuple(float(c) for c in traj.get("normal", (0.0, 0.0, 1.0))))
    if d == 2:
        angles = np.linspace(0, 2 * np.pi, 721)
        ring = np.column_stack([circle.center[0] + circle.radius * np.cos(angles),
                                circle.center[1] + circle.radius * np.sin(angles)])
        try:
            check_reachable(model, ring)
        except InputError as exc:
            raise InputError(source, "trajectory", exc.expected, exc.got) from None
    return circle, rest


def _scaled(model: Model | SpatialModel, scale: dict[str, float]) -> Model | SpatialModel:
    """The model with ``[model.scale]`` factors applied (the plant that is simulated)."""
    if isinstance(model, SpatialModel):
        return _scaled_spatial(model, scale)
    if scale.get("inertia", 1.0) != 1.0:
        raise InputError(model.source, "model.scale.inertia", "a spatial model (scale I for a "
                         "planar one)", scale["inertia"])
    scale = {k: f for k, f in scale.items() if k != "inertia"}
    changes = {k: np.asarray(getattr(model, k)) * f for k, f in scale.items()
               if k != "gravity" and f != 1.0}
    scaled = model.replace(**changes, gravity=model.gravity * scale.get("gravity", 1.0))
    for j, (lc, l) in enumerate(zip(scaled.lc, scaled.l, strict=True)):
        if lc > l:
            raise InputError(model.source, f"links.lc[{j}]", f"a value in [0, l[{j}]] after "
                             "[model.scale] (scale lc no more than l)", lc)
    return scaled


def _scaled_spatial(model: SpatialModel, scale: dict[str, float]) -> SpatialModel:
    """A spatial model scaled: actuators, body masses and inertias, gravity."""
    for key in ("l", "lc", "I"):
        if scale.get(key, 1.0) != 1.0:
            raise InputError(model.source, f"model.scale.{key}", "a planar model (a spatial "
                             "model's geometry is its URDF's; scale m or inertia)", scale[key])
    changes = {k: np.asarray(getattr(model, k)) * f for k, f in scale.items()
               if k in model._per_joint and f != 1.0}
    scaled = model.replace(**changes, gravity=tuple(g * scale.get("gravity", 1.0)
                                                    for g in model.gravity))
    if scale.get("m", 1.0) != 1.0 or scale.get("inertia", 1.0) != 1.0:
        scaled = scaled.scaled_bodies(mass=scale.get("m", 1.0), inertia=scale.get("inertia", 1.0))
    return scaled


def _node(table: dict, dotted: str) -> dict:
    for part in dotted.split("."):
        table = table[part]
    return table


def _merge(base: dict, top: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in top.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


@lru_cache(maxsize=32)
def _load_model(path: str, mtime_ns: int) -> Model:
    """A model file read once per version (sweeps and tuners re-validate scenarios often)."""
    return load_model(path)


def _resolve_model(name: str, source: str, base: Path | None) -> Model:
    candidates = [Path(name)] if Path(name).is_absolute() else []
    if base is not None and not candidates:
        candidates.append(base / name)
    stem = Path(name).stem
    packaged = packaged_model_path(stem)
    candidates.append(packaged)
    for path in candidates:
        if path.is_file():
            return _load_model(str(path.resolve()), path.stat().st_mtime_ns)
    raise InputError(source, "model.file", "an existing model file (relative to the scenario) "
                     "or a packaged model name (two_link_paper, three_link)", name)
