"""A URDF file reduced to the :class:`~.chain.SerialChain` from one link to another.

yourdfpy parses the file (never its meshes). It accepts much that is not URDF: it recovers
from XML syntax errors, reads a missing mass as 0 and missing inertia entries as 1, takes
any joint type and checks neither numbers nor the tree. So a light look at the XML comes
first and rejects those with an :class:`InputError` that names the element.

The reduction is Pinocchio's ``buildReducedModel`` with every joint off the base-to-tip
path locked at zero: the revolute and continuous joints on the path move; fixed joints on
it are composed into the next placement (or the tip's); every other link is merged into
the body of the nearest moving joint above it, or dropped if none is (the base is fixed).
"""

from __future__ import annotations

import importlib.metadata
import math
from pathlib import Path
from xml.etree import ElementTree

import numpy as np

from .chain import ChainJoint, Inertial, Placement, SerialChain
from .errors import InputError, require

__all__ = ["load_chain"]

_MOVING = ("revolute", "continuous")
_TYPES = (*_MOVING, "fixed", "prismatic", "floating", "planar")
_INERTIA = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")


def example_robot_urdf(relative: str) -> Path | None:
    """A URDF of the ``example-robot-data`` package (``panda_description/urdf/panda.urdf``),
    or None when the package (``pip install example-robot-data``) or the file is missing."""

    try:
        files = importlib.metadata.files("example-robot-data") or ()
    except importlib.metadata.PackageNotFoundError:
        return None
    for file in files:
        if str(file).endswith("example-robot-data/robots/" + relative):
            return Path(file.locate())
    return None


def load_chain(path: str | Path, base: str, tip: str, source: str | None = None) -> SerialChain:
    """The chain of moving joints from link ``base`` to link ``tip`` of the URDF at ``path``.

    Errors name ``source`` (default: the path) and the offending element.
    """
    yourdfpy = require("yourdfpy", "urdf")
    path = Path(path)
    src = source if source is not None else str(path)
    _check_xml(path, src)
    try:
        robot = yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False,
                                   build_collision_scene_graph=False,
                                   load_collision_meshes=False).robot
    except Exception as exc:  # yourdfpy's own checks (visuals, limits, ...) raise anything
        raise InputError(src, "(urdf)", "a URDF that yourdfpy reads", str(exc)) from None
    links = {link.name: link for link in robot.links}
    parent = _parent_joints(robot, src)
    for end, name in (("base", base), ("tip", tip)):
        if name not in links:
            raise InputError(src, end, "the name of a link in the URDF", name)
    path_joints = _path(parent, base, tip, src)
    moving = [joint for joint in path_joints if joint.type != "fixed"]
    children: dict[str, list] = {name: [] for name in links}
    for joint in robot.joints:
        children[joint.parent].append(joint)
    chain = []
    T = np.eye(4)
    for joint in path_joints:
        T = T @ _origin(joint.origin)
        if joint.type == "fixed":
            continue
        k = len(chain)
        axis = np.asarray(joint.axis, float)
        norm = np.linalg.norm(axis)
        if not norm > 0.0:
            raise InputError(src, f"joint {joint.name!r}.axis", "a non-zero vector",
                             " ".join(map(str, axis)))
        stop = moving[k + 1] if k + 1 < len(moving) else None
        body = _body(joint, stop, links, children, src)
        chain.append(ChainJoint(joint.name, Placement.from_matrix(T), tuple((axis / norm).tolist()),
                                body))
        T = np.eye(4)
    return SerialChain(tuple(chain), Placement.from_matrix(T), base_link=base, tip_link=tip)


def _check_xml(path: Path, src: str) -> None:
    """Reject what yourdfpy would take silently or fail on with a traceback."""
    try:
        root = ElementTree.parse(path).getroot()
    except ElementTree.ParseError as exc:
        raise InputError(src, "(syntax)", f"well-formed XML ({exc})") from None
    except IsADirectoryError:
        raise InputError(src, "(file)", "a URDF file, not a directory") from None
    except OSError:
        raise InputError(src, "(file)", "an existing, readable URDF file") from None
    if root.tag != "robot" or not root.get("name"):
        raise InputError(src, "(root)", "a <robot name=\"...\"> element", root.tag)
    names = set()
    for link in root.findall("link"):
        name = _name(link, "link", names, src)
        inertial = link.find("inertial")
        if inertial is not None:
            _check_inertial(inertial, f"link {name!r}.inertial", src)
    links, names = names, set()
    for joint in root.findall("joint"):
        name = _name(joint, "joint", names, src)
        key = f"joint {name!r}"
        if joint.get("type") not in _TYPES:
            raise InputError(src, f"{key}.type", f"one of {', '.join(_TYPES)}", joint.get("type"))
        for end in ("parent", "child"):
            element = joint.find(end)
            if element is None or element.get("link") not in links:
                raise InputError(src, f"{key}.{end}", f"<{end} link=\"...\"/> naming a link",
                                 None if element is None else element.get("link"))
        _check_origin(joint.find("origin"), key, src)
        if joint.find("axis") is not None:
            _numbers(joint.find("axis").get("xyz", "1 0 0"), f"{key}.axis", src)


def _name(element: ElementTree.Element, kind: str, seen: set[str], src: str) -> str:
    name = element.get("name")
    if not name:
        raise InputError(src, f"<{kind}>", "a name attribute", name)
    if name in seen:
        raise InputError(src, f"{kind} {name!r}", f"one <{kind}> of that name (it appears twice)")
    seen.add(name)
    return name


def _check_inertial(inertial: ElementTree.Element, key: str, src: str) -> None:
    _check_origin(inertial.find("origin"), key, src)
    mass = inertial.find("mass")
    if mass is None:
        raise InputError(src, f"{key}.mass", "a <mass value=\"...\"/> element (missing)")
    (value,) = _numbers(mass.get("value", ""), f"{key}.mass", src, 1)
    if value < 0.0:
        raise InputError(src, f"{key}.mass", "a non-negative mass", value)
    inertia = inertial.find("inertia")
    if inertia is None:
        raise InputError(src, f"{key}.inertia", "an <inertia ixx=... izz=.../> element (missing)")
    for name in _INERTIA:
        _numbers(inertia.get(name, ""), f"{key}.inertia.{name}", src, 1)


def _check_origin(origin: ElementTree.Element | None, key: str, src: str) -> None:
    if origin is not None:
        for name in ("xyz", "rpy"):
            _numbers(origin.get(name, "0 0 0"), f"{key}.origin.{name}", src)


def _numbers(text: str, key: str, src: str, count: int = 3) -> tuple[float, ...]:
    try:
        values = tuple(float(word) for word in text.split())
    except ValueError:
        values = ()
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise InputError(src, key, f"{count} finite number{'s' if count > 1 else ''}", text)
    return values


def _parent_joints(robot, src: str) -> dict:
    """The joint above each link; a link with two parents or a cycle is an error."""
    parent = {}
    for joint in robot.joints:
        if joint.child in parent:
            raise InputError(src, f"link {joint.child!r}", "one parent joint",
                             [parent[joint.child].name, joint.name])
        parent[joint.child] = joint
    done: set[str] = set()
    for start in parent:
        seen = []
        link = start
        while link in parent and link not in done:
            if link in seen:
                cycle = [parent[name].name for name in seen[seen.index(link):]]
                raise InputError(src, f"link {link!r}", "a kinematic tree (no closed loop)", cycle)
            seen.append(link)
            link = parent[link].parent
        done.update(seen)
    return parent


def _path(parent: dict, base: str, tip: str, src: str) -> list:
    """The joints from ``base`` down to ``tip``, of which at least one moves and none slides."""
    joints = []
    link = tip
    while link != base:
        if link not in parent:
            raise InputError(src, "tip", f"a link below the base link {base!r}", tip)
        joints.append(parent[link])
        link = parent[link].parent
    joints.reverse()
    for joint in joints:
        if joint.type not in (*_MOVING, "fixed"):
            raise InputError(src, f"joint {joint.name!r}", "a revolute, continuous or fixed joint "
                             "on the path from base to tip (others only off it, locked at zero)",
                             joint.type)
        if joint.type != "fixed" and joint.mimic is not None:
            raise InputError(src, f"joint {joint.name!r}.mimic", "no <mimic> on a moving joint "
                             "of the path (its angle would be independent)")
    if all(joint.type == "fixed" for joint in joints):
        raise InputError(src, "tip", "a link that a revolute or continuous joint moves relative "
                         f"to {base!r}", tip)
    return joints


def _origin(origin: np.ndarray | None) -> np.ndarray:
    return np.eye(4) if origin is None else np.asarray(origin, float)


def _body(joint, stop, links: dict, children: dict, src: str) -> Inertial:
    """The rigid body that ``joint`` carries: its child link and everything below it except
    the subtree of the next moving joint ``stop``, in the child link's frame."""
    child = joint.child
    if links[child].inertial is None:
        raise InputError(src, f"link {child!r}.inertial",
                         f"an <inertial> element (the link is moved by joint {joint.name!r})")
    parts = []
    stack = [(child, np.eye(4))]
    while stack:
        name, T = stack.pop()
        inertial = links[name].inertial
        if inertial is not None:
            frame = T @ _origin(inertial.origin)
            R = frame[:3, :3]
            inertia = R @ np.asarray(inertial.inertia, float) @ R.T
            parts.append((float(inertial.mass), frame[:3, 3], inertia))
        stack.extend((j.child, T @ _origin(j.origin)) for j in children[name] if j is not stop)
    mass = sum(m for m, _, _ in parts)
    if not mass > 0.0:
        raise InputError(src, f"link {child!r}.inertial.mass",
                         f"a positive mass for the body of joint {joint.name!r} (with the links "
                         "merged into it)", mass)
    com = sum(m * c for m, c, _ in parts) / mass
    inertia = np.zeros((3, 3))
    for m, c, I in parts:
        d = c - com
        inertia += I + m * (d @ d * np.eye(3) - np.outer(d, d))
    inertia = (inertia + inertia.T) / 2
    upper = inertia[np.triu_indices(3)]  # xx, xy, xz, yy, yz, zz
    return Inertial(mass, tuple(com.tolist()), tuple(upper.tolist()))
