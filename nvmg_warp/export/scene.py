"""Several soft bodies and rigid objects in one MuJoCo scene: :class:`Scene` -> one MJCF + its .msh files.

A :class:`Scene` holds soft bodies (:class:`~nvmg_warp.sim.SimBody`, placed by position, orientation
and an origin rule), rigid objects (box, sphere, capsule, cylinder, ellipsoid, mesh; free, fixed, or
on a slide driven by a force-limited position actuator), a floor and actuated two-finger grippers
(:class:`ParallelGripper`). :meth:`Scene.write` writes ``NAME.xml`` and one ``BODY.msh`` per soft
body, every file first into a temporary folder beside the destination, compiled and stepped there
by MuJoCo (when installed), then moved into place (.msh files first, the XML last): a failure
leaves nothing new under the final names.

Conventions (SI units): positions [m]; ``quat`` is MuJoCo's ``(w, x, y, z)``; ``euler`` is in degrees,
intrinsic x-y-z (MuJoCo's default ``eulerseq="xyz"``). Rigid ``size`` follows MuJoCo: box and
ellipsoid half-extents (3,), sphere radius (1,), capsule and cylinder ``(radius, half_length)`` along
the local z axis. Soft-body contact parameters and the scene's time step come from
:func:`~nvmg_warp.export.mjcf.contact_for_body` (the smallest step any body needs; every flex's
solref made for it). A flex's contact has ``priority`` 1 (:class:`~nvmg_warp.export.mjcf.FlexMaterial`), so
in a rigid-soft contact against a rigid geom of priority 0 MuJoCo uses the flex's solref, solimp,
friction and condim as they are (set the soft body's ``friction`` for the grasp); a rigid geom with
``priority`` > 1 replaces them wholly, so leave it 0 unless its solref/solimp are set. (MuJoCo 4.0's
per-flex ``solmix`` weight, used until MuJoCo 4.1 removed it, kept the larger friction.)

Bad input raises :class:`SceneError` (a :class:`~nvmg_warp.errors.ConfigError`) naming the value.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from nvmg_warp.errors import ConfigError, ExportError

from .mjcf import (
    FlexMaterial,
    SceneOptions,
    _elastic3d_custom,
    contact_for_body,
    flexcomp_element,
    load_model,
    scene_root,
)

__all__ = ["Scene", "SceneError", "SoftPlacement", "RigidObject", "ParallelGripper", "GripperControl",
           "RIGID_KINDS", "ORIGINS", "JOINTS", "TET_SUFFIXES", "load_tet_body", "euler_to_quat", "quat_to_matrix",
           "load_scene_toml", "scene_from_spec"]

#: Rigid geom kinds and the length of their MuJoCo ``size``.
RIGID_KINDS = {"box": 3, "sphere": 1, "capsule": 2, "cylinder": 2, "ellipsoid": 3, "mesh": 0}

#: Soft-body sources read as finished tet meshes (``mesh --for-sim`` output, other meshers' files).
TET_SUFFIXES = (".msh", ".vtu", ".vtk", ".mesh", ".inp")

#: How a rigid object is attached: a free joint, welded to the world, or a slide (optionally actuated).
JOINTS = ("free", "fixed", "slide")

#: Where the ``pos`` of a soft body puts it: the bottom centre of its (rotated) bounding box, the
#: centre of that box, its volume centroid, or its own frame as meshed.
ORIGINS = ("bottom", "center", "centroid", "input")


class SceneError(ConfigError):
    """A scene description is invalid: duplicate or bad names, unknown kinds, bad sizes, overlaps."""


# ----------------------------------------------------------------------------------------- rotations


def euler_to_quat(euler_deg) -> np.ndarray:
    """Quaternion ``(w, x, y, z)`` of intrinsic x-y-z Euler angles [deg] (MuJoCo's default), (4,) f64."""
    e = _vec3(euler_deg, "euler")
    q = np.array([1.0, 0.0, 0.0, 0.0])
    for axis, ang in enumerate(np.radians(e)):
        r = np.zeros(4)
        r[0] = math.cos(ang / 2)
        r[1 + axis] = math.sin(ang / 2)
        q = _quat_mul(q, r)  # intrinsic: post-multiply
    return q


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def quat_to_matrix(quat) -> np.ndarray:
    """Rotation matrix (3,3) f64 of a quaternion ``(w, x, y, z)`` (normalized first)."""
    w, x, y, z = np.asarray(quat, dtype=np.float64) / np.linalg.norm(quat)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _vec3(v, what: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).ravel() if v is not None else None
    if a is None or a.shape != (3,) or not np.isfinite(a).all():
        raise SceneError(f"{what} must be 3 finite numbers, got {v!r}")
    return a


def _orientation(quat, euler, what: str) -> np.ndarray:
    """Unit quaternion from ``quat`` or ``euler`` (at most one given)."""
    if quat is not None and euler is not None:
        raise SceneError(f"{what}: give quat or euler, not both")
    if euler is not None:
        return euler_to_quat(euler)
    if quat is None:
        return np.array([1.0, 0.0, 0.0, 0.0])
    q = np.asarray(quat, dtype=np.float64).ravel()
    if q.shape != (4,) or not np.isfinite(q).all() or not np.linalg.norm(q) > 1e-12:
        raise SceneError(f"{what}: quat must be 4 finite numbers (w, x, y, z), not all 0, got {quat!r}")
    return q / np.linalg.norm(q)


def _fmt(x: float) -> str:
    return format(float(x), ".9g")


def _vecs(v) -> str:
    return " ".join(_fmt(x) for x in np.asarray(v, dtype=np.float64).ravel())


# ----------------------------------------------------------------------------------------- parts


@dataclass
class SoftPlacement:
    """A soft body placed in the scene.

    Attributes:
        name: Flexcomp name (unique in the scene).
        points: Rest vertices in the flexcomp frame [m], (V,3) f64 (rotated, origin at ``pos``).
        tets: (T,4) int32.
        material: Material and contact parameters.
        pos: Flexcomp position in the world [m], (3,).
        body: The source :class:`~nvmg_warp.sim.SimBody`.
    """

    name: str
    points: np.ndarray
    tets: np.ndarray
    material: FlexMaterial
    pos: np.ndarray
    body: object = None

    def world_points(self) -> np.ndarray:
        """Rest vertices in the world frame [m], (V,3) f64."""
        return self.points + self.pos

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """World bounding box ``(lo, hi)`` of the vertices [m]."""
        w = self.world_points()
        return w.min(0), w.max(0)


@dataclass
class RigidObject:
    """A rigid object: one geom in a body that is free, fixed to the world, or on an actuated slide.

    Attributes:
        name: Body and geom name (unique in the scene).
        kind: One of :data:`RIGID_KINDS`.
        size: MuJoCo geom size (see the module docstring); empty for meshes.
        pos: World position [m], (3,).
        quat: Orientation ``(w, x, y, z)``, (4,).
        joint: One of :data:`JOINTS`: ``free`` (falls, can be pushed), ``fixed`` (welded to the
            world) or ``slide`` (moves along ``axis``; a press plate, a pusher).
        axis: Slide axis in the world frame, (3,).
        kp: Slide only: gain [N/m] of a position actuator named ``NAME`` driving the slide (target
            = displacement from ``pos`` along ``axis`` [m]); ``None``: no actuator.
        force_limit: Slide actuator force limit [N] (``None``: unlimited).
        ctrlrange: Slide actuator target range [m].
        damping: Slide joint damping [N s/m].
        gravcomp: Cancel the object's weight (``gravcomp="1"``), as a robot carrying it would.
        mass: Mass [kg] (moving bodies); ``None``: from ``density``.
        density: [kg/m^3] when ``mass`` is None.
        friction: MuJoCo geom friction (sliding, torsional, rolling).
        condim: Contact dimensionality (1, 3, 4, 6).
        solref, solimp: Contact solver parameters; ``None``: MuJoCo's defaults.
        priority: Contact priority; the higher side's parameters are used in a contact.
        rgba: Colour.
        vertices, faces: Mesh kinds: the surface in the object frame [m] (vertices scaled).
    """

    name: str
    kind: str
    size: np.ndarray
    pos: np.ndarray
    quat: np.ndarray
    joint: str = "free"
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    kp: float | None = None
    force_limit: float | None = None
    ctrlrange: tuple[float, float] = (-1.0, 1.0)
    damping: float = 0.0
    gravcomp: bool = False
    mass: float | None = None
    density: float = 1000.0
    friction: tuple[float, float, float] = (1.0, 0.005, 0.0001)
    condim: int = 3
    solref: tuple[float, float] | None = None
    solimp: tuple[float, ...] | None = None
    priority: int = 0
    rgba: tuple[float, float, float, float] = (0.6, 0.6, 0.65, 1.0)
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None

    def local_extent_points(self) -> np.ndarray:
        """Points whose hull bounds the geom in its own frame [m], (K,3)."""
        s = self.size
        if self.kind == "mesh":
            return np.asarray(self.vertices, dtype=np.float64)
        if self.kind in ("box", "ellipsoid"):
            h = s
        elif self.kind == "sphere":
            h = np.array([s[0], s[0], s[0]])
        else:  # capsule (hemispherical caps) and cylinder along local z
            h = np.array([s[0], s[0], s[1] + (s[0] if self.kind == "capsule" else 0.0)])
        corners = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)
        return corners * h

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """World bounding box ``(lo, hi)`` [m] (of the rotated local bounding box)."""
        w = self.local_extent_points() @ quat_to_matrix(self.quat).T + self.pos
        return w.min(0), w.max(0)

    def geom_attrs(self) -> dict:
        """MJCF attributes of the geom."""
        a = {"name": self.name, "type": self.kind, "rgba": _vecs(self.rgba), "friction": _vecs(self.friction),
             "condim": str(int(self.condim)), "priority": str(int(self.priority))}
        if self.kind == "mesh":
            a["mesh"] = f"{self.name}_mesh"
        else:
            a["size"] = _vecs(self.size)
        if self.joint != "fixed":
            if self.mass is not None:
                a["mass"] = _fmt(self.mass)
            else:
                a["density"] = _fmt(self.density)
        if self.solref is not None:
            a["solref"] = _vecs(self.solref)
        if self.solimp is not None:
            a["solimp"] = _vecs(self.solimp)
        return a


@dataclass(frozen=True)
class ParallelGripper:
    """A two-finger parallel gripper: a palm on a vertical slide (lift) and two fingers on slides.

    The fingers close along the gripper's x axis (the world x axis turned by ``yaw`` about z). Each
    joint has a position actuator with a force limit; the fingers are pads (boxes) whose contact
    parameters win against soft bodies (``priority``). With ``gravity_compensation`` the gripper's
    own weight is carried by MuJoCo's ``gravcomp`` (as a robot arm would), so the force limits are
    what the gripper can apply to the object.

    Actuators (``name`` prefixed): ``NAME_lift`` (target lift [m] from ``pos``), ``NAME_left`` and
    ``NAME_right`` (target closure of each finger [m] from the open position, 0 .. opening/2).
    Finger pad geoms: ``NAME_left_pad``, ``NAME_right_pad``. Drive it with :class:`GripperControl`.

    Attributes:
        name: Name prefix (unique in the scene).
        pos: Grasp centre at lift 0 [m]: midway between the open pads' inner faces, at mid pad height.
        yaw: Rotation about the world z axis [deg].
        opening: Gap between the inner pad faces when open [m].
        pad_size: Full pad size (thickness along x, width along y, length along z) [m].
        reach: Height of the palm's underside above the grasp centre [m] (fingers this long reach
            round a tall object); ``None``: the pad's top, half the pad length. A finger link from
            the pad to the palm is drawn but does not collide.
        finger_force: Force limit of each finger actuator [N].
        lift_force: Force limit of the lift actuator [N].
        lift_range: Lift joint range [m] relative to ``pos``.
        finger_kp, lift_kp: Position gains [N/m].
        finger_damping, lift_damping: Joint damping [N s/m] (no overshoot at the gains above).
        finger_mass, palm_mass: [kg].
        friction: Pad friction (sliding, torsional, rolling).
        condim: Pad contact dimensionality (4: sliding + torsional friction, resists the object turning).
        solref, solimp: Pad contact parameters (``None``: MuJoCo's defaults). Against a soft body
            the flex's own solref/solimp, friction and condim are used (its contact ``priority`` 1
            beats the pad's 0, see :func:`~nvmg_warp.export.mjcf.contact_for_body`): the grasp's
            friction is the soft body's.
        priority: Pad contact priority; above the flex's 1 the pad's parameters replace the flex's
            entirely (its solref/solimp included), so leave it 0 unless those are set.
        gravity_compensation: Cancel the gripper's weight (``gravcomp="1"``).
        rgba: Colour.
    """

    name: str = "gripper"
    pos: tuple[float, float, float] = (0.0, 0.0, 0.05)
    yaw: float = 0.0
    opening: float = 0.10
    pad_size: tuple[float, float, float] = (0.01, 0.04, 0.05)
    reach: float | None = None
    finger_force: float = 10.0
    lift_force: float = 20.0
    lift_range: tuple[float, float] = (-0.05, 0.25)
    finger_kp: float = 2000.0
    lift_kp: float = 2000.0
    finger_damping: float = 60.0
    lift_damping: float = 100.0
    finger_mass: float = 0.05
    palm_mass: float = 0.2
    friction: tuple[float, float, float] = (1.0, 0.01, 0.0001)
    condim: int = 4
    solref: tuple[float, float] | None = None
    solimp: tuple[float, ...] | None = None
    priority: int = 0
    gravity_compensation: bool = True
    rgba: tuple[float, float, float, float] = (0.35, 0.35, 0.4, 1.0)

    def validate(self) -> ParallelGripper:
        """Raise :class:`SceneError` naming the first bad value; return ``self``."""
        _vec3(self.pos, f"gripper {self.name}: pos")
        pad = np.asarray(self.pad_size, dtype=np.float64)
        if pad.shape != (3,) or not (pad > 0).all():
            raise SceneError(f"gripper {self.name}: pad_size must be 3 positive lengths [m], got {self.pad_size!r}")
        for key in ("opening", "finger_force", "lift_force", "finger_kp", "lift_kp", "finger_mass", "palm_mass"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise SceneError(f"gripper {self.name}: {key} must be > 0, got {v!r}")
        if self.reach is not None and not self.reach >= 0.5 * pad[2]:
            raise SceneError(f"gripper {self.name}: reach must be >= half the pad length {0.5 * pad[2]:g} m, "
                             f"got {self.reach!r}")
        for key in ("finger_damping", "lift_damping"):
            if not getattr(self, key) >= 0:
                raise SceneError(f"gripper {self.name}: {key} must be >= 0, got {getattr(self, key)!r}")
        lo, hi = self.lift_range
        if not lo < hi:
            raise SceneError(f"gripper {self.name}: lift_range must be (low, high) with low < high, "
                             f"got {self.lift_range!r}")
        if int(self.condim) not in (1, 3, 4, 6):
            raise SceneError(f"gripper {self.name}: condim must be 1, 3, 4 or 6, got {self.condim!r}")
        return self

    @property
    def quat(self) -> np.ndarray:
        """Orientation ``(w, x, y, z)`` of the gripper frame (yaw about z)."""
        return euler_to_quat((0.0, 0.0, self.yaw))

    @property
    def actuators(self) -> tuple[str, str, str]:
        """Actuator names ``(lift, left, right)``."""
        return f"{self.name}_lift", f"{self.name}_left", f"{self.name}_right"

    def part_names(self) -> list[str]:
        """Every body, joint, geom and actuator name the gripper takes."""
        n = self.name
        return [n, *self.actuators, *self.pad_geoms, f"{n}_palm", f"{n}_left_link", f"{n}_right_link"]

    @property
    def pad_geoms(self) -> tuple[str, str]:
        """Finger pad geom names ``(left, right)``."""
        return f"{self.name}_left_pad", f"{self.name}_right_pad"

    def _local_boxes(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(centre, half-size) of the palm and the open pads in the gripper frame."""
        t, w, length = (float(x) for x in self.pad_size)
        half_gap = 0.5 * float(self.opening)
        pads = [(np.array([s * (half_gap + t / 2), 0.0, 0.0]), np.array([t / 2, w / 2, length / 2])) for s in (-1, 1)]
        palm = (np.array([0.0, 0.0, self.palm_height + t / 2]), np.array([half_gap + t, w / 2, t / 2]))
        return [palm, *pads]

    @property
    def palm_height(self) -> float:
        """Height of the palm's underside above the grasp centre [m]."""
        return float(self.reach) if self.reach is not None else 0.5 * float(self.pad_size[2])

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """World bounding box of palm and open pads at lift 0 [m]."""
        r = quat_to_matrix(self.quat)
        corners = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)
        pts = np.concatenate([(c + corners * h) @ r.T for c, h in self._local_boxes()]) + np.asarray(self.pos)
        return pts.min(0), pts.max(0)

    def pad_aabbs(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """World bounding boxes of the palm and each open pad at lift 0 (overlap checks)."""
        r = quat_to_matrix(self.quat)
        corners = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)
        out = []
        for c, h in self._local_boxes():
            p = (c + corners * h) @ r.T + np.asarray(self.pos)
            out.append((p.min(0), p.max(0)))
        return out

    def elements(self) -> tuple[ET.Element, list[ET.Element]]:
        """The gripper's worldbody ``<body>`` and its ``<position>`` actuators."""
        t, w, length = (float(x) for x in self.pad_size)
        half_gap = 0.5 * float(self.opening)
        grav = {"gravcomp": "1"} if self.gravity_compensation else {}
        base = ET.Element("body", {"name": self.name, "pos": _vecs(self.pos), "quat": _vecs(self.quat), **grav})
        lo, hi = self.lift_range
        ET.SubElement(base, "joint", {"name": f"{self.name}_lift", "type": "slide", "axis": "0 0 1",
                                      "range": f"{_fmt(lo)} {_fmt(hi)}", "damping": _fmt(self.lift_damping)})
        palm_c, palm_h = self._local_boxes()[0]
        ET.SubElement(base, "geom", {"name": f"{self.name}_palm", "type": "box", "pos": _vecs(palm_c),
                                     "size": _vecs(palm_h), "mass": _fmt(self.palm_mass), "rgba": _vecs(self.rgba)})
        pad = {"type": "box", "size": _vecs([t / 2, w / 2, length / 2]), "mass": _fmt(self.finger_mass),
               "rgba": _vecs(self.rgba), "friction": _vecs(self.friction), "condim": str(int(self.condim)),
               "priority": str(int(self.priority))}
        if self.solref is not None:
            pad["solref"] = _vecs(self.solref)
        if self.solimp is not None:
            pad["solimp"] = _vecs(self.solimp)
        for side, sign in (("left", -1.0), ("right", 1.0)):
            fb = ET.SubElement(base, "body", {"name": f"{self.name}_{side}",
                                              "pos": _vecs([sign * (half_gap + t / 2), 0.0, 0.0]), **grav})
            # joint axis points inward: the joint value is the finger's closure from the open position
            ET.SubElement(fb, "joint", {"name": f"{self.name}_{side}", "type": "slide",
                                        "axis": _vecs([-sign, 0.0, 0.0]), "range": f"0 {_fmt(half_gap)}",
                                        "damping": _fmt(self.finger_damping)})
            ET.SubElement(fb, "geom", {"name": f"{self.name}_{side}_pad", **pad})
            link = self.palm_height - length / 2
            if link > 1e-6:  # finger from the pad's top to the palm: drawn, never collides
                ET.SubElement(fb, "geom", {"name": f"{self.name}_{side}_link", "type": "box",
                                           "pos": _vecs([0.0, 0.0, length / 2 + link / 2]),
                                           "size": _vecs([t / 2, 0.4 * w / 2, link / 2]),
                                           "contype": "0", "conaffinity": "0", "mass": _fmt(0.2 * self.finger_mass),
                                           "rgba": _vecs(self.rgba)})
        acts = [ET.Element("position", {"name": f"{self.name}_lift", "joint": f"{self.name}_lift",
                                        "kp": _fmt(self.lift_kp), "ctrlrange": f"{_fmt(lo)} {_fmt(hi)}",
                                        "forcerange": f"{_fmt(-self.lift_force)} {_fmt(self.lift_force)}"})]
        for side in ("left", "right"):
            acts.append(ET.Element("position", {
                "name": f"{self.name}_{side}", "joint": f"{self.name}_{side}", "kp": _fmt(self.finger_kp),
                "ctrlrange": f"0 {_fmt(half_gap)}",
                "forcerange": f"{_fmt(-self.finger_force)} {_fmt(self.finger_force)}"}))
        return base, acts


class GripperControl:
    """Sets the controls of a :class:`ParallelGripper` in a compiled model and reads its state.

    Args:
        model: ``mujoco.MjModel`` compiled from the scene.
        gripper: The gripper description used to build it.
    """

    def __init__(self, model, gripper: ParallelGripper):
        import mujoco

        self.gripper = gripper
        self.act = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in gripper.actuators]
        self.joint_qpos = [int(model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)])
                           for n in gripper.actuators]
        self.pads = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in gripper.pad_geoms]
        if min(self.act + self.pads) < 0:
            raise SceneError(f"model has no gripper {gripper.name!r} (actuators {gripper.actuators})")

    def set(self, data, *, width: float | None = None, lift: float | None = None) -> None:
        """Target gap between the pads [m] (below the object's width: squeeze at the force limit) and lift [m]."""
        if width is not None:
            c = float(np.clip(0.5 * (self.gripper.opening - width), 0.0, 0.5 * self.gripper.opening))
            data.ctrl[self.act[1]] = c
            data.ctrl[self.act[2]] = c
        if lift is not None:
            data.ctrl[self.act[0]] = float(np.clip(lift, *self.gripper.lift_range))

    def lift(self, data) -> float:
        """Current lift [m]."""
        return float(data.qpos[self.joint_qpos[0]])

    def width(self, data) -> float:
        """Current gap between the pads' inner faces [m]."""
        return float(self.gripper.opening - data.qpos[self.joint_qpos[1]] - data.qpos[self.joint_qpos[2]])

    def pad_penetration(self, model, data, points: np.ndarray) -> np.ndarray:
        """Depth [m] of each point inside each pad box, (2, N) f64 (<= 0: outside)."""
        out = []
        for g in self.pads:
            local = (np.asarray(points) - data.geom_xpos[g]) @ data.geom_xmat[g].reshape(3, 3)
            half = model.geom_size[g]
            out.append(np.min(half - np.abs(local), axis=1))
        return np.stack(out)


# ----------------------------------------------------------------------------------------- scene


def _check_name(name, what: str) -> str:
    if not isinstance(name, str) or not name or not all(c.isalnum() or c in "_-." for c in name):
        raise SceneError(f"{what} name must be a non-empty string of letters, digits, '_', '-', '.', got {name!r}")
    return name


@dataclass
class Scene:
    """A MuJoCo scene of soft bodies, rigid objects and grippers.

    Args:
        name: Model name and the XML file stem.
        options: Timestep, solver iterations, gravity (the scene's ``<option>``; the integrator must
            be ``"discrete"`` for flex elasticity).
        floor: Add a floor plane at z = 0 named ``floor``.
        floor_friction: Floor friction (sliding).
        check_overlap: :meth:`write` refuses parts whose initial bounding boxes intersect (touching is
            allowed) and parts below the floor.
    """

    name: str = "scene"
    options: SceneOptions = field(default_factory=SceneOptions)
    floor: bool = True
    floor_friction: float = 1.0
    check_overlap: bool = True
    soft: list[SoftPlacement] = field(default_factory=list)
    rigid: list[RigidObject] = field(default_factory=list)
    grippers: list[ParallelGripper] = field(default_factory=list)

    def __post_init__(self):
        _check_name(self.name, "scene")
        if self.options.integrator != "discrete":
            raise SceneError(f"integrator {self.options.integrator!r}: MuJoCo 4.0 flex elasticity needs 'discrete'")

    # ---------------------------------------------------------------- adding parts

    def names(self) -> list[str]:
        """Every name taken (soft bodies, rigid objects, gripper prefixes and the floor)."""
        out = [s.name for s in self.soft] + [r.name for r in self.rigid]
        for g in self.grippers:
            out += g.part_names()
        return out + (["floor"] if self.floor else [])

    def _claim(self, name: str, what: str, *, soft: bool = False) -> str:
        _check_name(name, what)
        taken = self.names()
        if name in taken:
            raise SceneError(f"duplicate name {name!r}: every body in a scene needs its own name")
        # MuJoCo names a flexcomp's vertex bodies NAME_0, NAME_1, ...
        for s in self.soft:
            if re.fullmatch(rf"{re.escape(s.name)}_\d+", name):
                raise SceneError(f"name {name!r} is taken by a vertex body of soft body {s.name!r} "
                                 f"(MuJoCo names them {s.name}_0, {s.name}_1, ...)")
        if soft:
            clash = [n for n in taken if re.fullmatch(rf"{re.escape(name)}_\d+", n)]
            if clash:
                raise SceneError(f"soft body name {name!r} would clash with {clash[0]!r} "
                                 f"(MuJoCo names its vertex bodies {name}_0, {name}_1, ...)")
        return name

    def add_soft(self, body, *, name: str | None = None, pos=None, quat=None, euler=None,
                 origin: str = "bottom", material: FlexMaterial | None = None) -> SoftPlacement:
        """Place a soft body.

        Args:
            body: A :class:`~nvmg_warp.sim.SimBody` (points [m], tets, material).
            name: Flexcomp name; default ``body.name``.
            pos: Where ``origin`` goes in the world [m]; default ``body.pos`` (else the world origin).
            quat: Orientation ``(w, x, y, z)`` applied to the body first.
            euler: Or the orientation as x-y-z intrinsic angles [deg].
            origin: One of :data:`ORIGINS`, taken after the rotation. ``bottom``: the bottom centre of
                the rotated bounding box sits one contact radius above ``pos``, so ``pos[2] = 0`` rests
                the body on the floor (the flex collides with spheres of that radius round its vertices).
            material: Replaces ``body.material``.

        Returns:
            The :class:`SoftPlacement`.
        """
        name = self._claim(name or getattr(body, "name", None) or "body", "soft body", soft=True)
        if origin not in ORIGINS:
            raise SceneError(f"soft body {name}: origin must be one of {', '.join(ORIGINS)}, got {origin!r}")
        try:
            pts = np.asarray(getattr(body, "points", None), dtype=np.float64)
            tets = np.asarray(getattr(body, "tets", None))
        except (TypeError, ValueError):
            pts = tets = np.zeros(0)
        if pts.ndim != 2 or pts.shape[1:] != (3,) or tets.ndim != 2 or tets.shape[1:] != (4,) or not len(tets):
            raise SceneError(f"soft body {name}: expected a SimBody with points (V,3) and tets (T,4), "
                             f"got {type(body).__name__}")
        r = quat_to_matrix(_orientation(quat, euler, f"soft body {name}"))
        p = pts @ r.T
        lo, hi = p.min(0), p.max(0)
        mat = (material or getattr(body, "material", None) or FlexMaterial())
        try:
            mat.validate()
        except ValueError as exc:
            raise SceneError(f"soft body {name}: {exc}") from exc
        if origin == "bottom":
            radius = contact_for_body(p, tets, mat).radius
            o = np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), lo[2] - radius])
        elif origin == "center":
            o = 0.5 * (lo + hi)
        elif origin == "centroid":
            from nvmg_warp.mesh import signed_volumes

            v = signed_volumes(p, tets)
            o = (p[tets].mean(axis=1) * v[:, None]).sum(0) / v.sum()
        else:
            o = np.zeros(3)
        if pos is None:
            pos = getattr(body, "pos", None)
        pos = np.zeros(3) if pos is None else _vec3(pos, f"soft body {name}: pos")
        placed = SoftPlacement(name, p - o, tets.astype(np.int32), mat, pos, body)
        self.soft.append(placed)
        return placed

    def add_rigid(self, kind: str, *, name: str, size=None, pos=(0.0, 0.0, 0.0), quat=None, euler=None,
                  joint: str = "free", axis=(0.0, 0.0, 1.0), kp: float | None = None,
                  force_limit: float | None = None, ctrlrange=(-1.0, 1.0), damping: float = 0.0,
                  gravcomp: bool = False, mass: float | None = None, density: float = 1000.0,
                  friction=(1.0, 0.005, 0.0001), condim: int = 3, solref=None, solimp=None, priority: int = 0,
                  rgba=(0.6, 0.6, 0.65, 1.0), mesh=None, scale: float = 1.0) -> RigidObject:
        """Place a rigid object.

        Args:
            kind: One of :data:`RIGID_KINDS`.
            name: Body/geom name.
            size: MuJoCo size (box/ellipsoid half-extents (3,), sphere radius, capsule/cylinder
                (radius, half_length)) [m].
            pos: World position of the object frame (the geom centre; a mesh's own origin) [m].
            quat: Orientation ``(w, x, y, z)``.
            euler: Or the orientation as x-y-z intrinsic angles [deg].
            joint: ``free``, ``fixed`` or ``slide`` (see :class:`RigidObject`).
            axis: Slide axis (world frame).
            kp: Slide: position-actuator gain [N/m] (actuator ``NAME``); ``None``: unactuated.
            force_limit: Slide actuator force limit [N]; ``None``: unlimited.
            ctrlrange: Slide actuator target range [m] (displacement from ``pos`` along ``axis``).
            damping: Slide joint damping [N s/m].
            gravcomp: Cancel the object's weight.
            mass: Mass [kg] (moving objects).
            density: Density [kg/m^3] when ``mass`` is None.
            friction: Sliding (or (sliding, torsional, rolling)) friction.
            condim: Contact dimensionality (1, 3, 4, 6).
            solref: Contact ``(timeconst [s], dampratio)``; ``None``: MuJoCo's default.
            solimp: Contact impedance (5 numbers); ``None``: MuJoCo's default.
            priority: Contact priority (higher wins against a soft body's parameters).
            rgba: Colour.
            mesh: ``kind="mesh"``: a surface file (OBJ/STL/PLY/...) or ``(vertices, faces)``.
            scale: ``kind="mesh"``: factor from the mesh's units to metres.
        """
        name = self._claim(name, "rigid object")
        if kind not in RIGID_KINDS:
            raise SceneError(f"rigid object {name}: unknown kind {kind!r}; choose from {', '.join(RIGID_KINDS)}")
        verts = faces = None
        if kind == "mesh":
            if mesh is None:
                raise SceneError(f"rigid object {name}: kind 'mesh' needs mesh=(file or (vertices, faces))")
            verts, faces = self._load_mesh(mesh, name)
            if not scale > 0:
                raise SceneError(f"rigid object {name}: scale must be > 0, got {scale!r}")
            verts = verts * float(scale)
            s = np.zeros(0)
        else:
            s = np.atleast_1d(np.asarray(size if size is not None else [], dtype=np.float64)).ravel()
            n = RIGID_KINDS[kind]
            if s.shape != (n,) or not (np.isfinite(s).all() and (s > 0).all()):
                raise SceneError(f"rigid object {name}: a {kind} needs size = {n} positive numbers [m] "
                                 f"(MuJoCo's geom size), got {size!r}")
        fr = np.atleast_1d(np.asarray(friction, dtype=np.float64)).ravel()
        if fr.size == 1:
            fr = np.array([fr[0], 0.005, 0.0001])
        if fr.shape != (3,) or not (fr >= 0).all():
            raise SceneError(f"rigid object {name}: friction must be 1 or 3 numbers >= 0, got {friction!r}")
        if int(condim) not in (1, 3, 4, 6):
            raise SceneError(f"rigid object {name}: condim must be 1, 3, 4 or 6, got {condim!r}")
        if joint not in JOINTS:
            raise SceneError(f"rigid object {name}: joint must be one of {', '.join(JOINTS)}, got {joint!r}")
        ax = _vec3(axis, f"rigid object {name}: axis")
        if not np.linalg.norm(ax) > 0:
            raise SceneError(f"rigid object {name}: axis must not be zero")
        if kp is not None and (joint != "slide" or not kp > 0):
            raise SceneError(f"rigid object {name}: kp (an actuator) needs joint='slide' and kp > 0, "
                             f"got joint={joint!r} kp={kp!r}")
        if force_limit is not None and not force_limit > 0:
            raise SceneError(f"rigid object {name}: force_limit must be > 0 N, got {force_limit!r}")
        lo_hi = tuple(float(x) for x in ctrlrange)
        if len(lo_hi) != 2 or not lo_hi[0] < lo_hi[1]:
            raise SceneError(f"rigid object {name}: ctrlrange must be (low, high) with low < high, got {ctrlrange!r}")
        if not damping >= 0:
            raise SceneError(f"rigid object {name}: damping must be >= 0, got {damping!r}")
        if mass is not None and not mass > 0:
            raise SceneError(f"rigid object {name}: mass must be > 0 kg, got {mass!r}")
        if mass is None and not density > 0:
            raise SceneError(f"rigid object {name}: density must be > 0 kg/m^3, got {density!r}")
        obj = RigidObject(name, kind, s, _vec3(pos, f"rigid object {name}: pos"),
                          _orientation(quat, euler, f"rigid object {name}"), joint=joint,
                          axis=tuple(ax / np.linalg.norm(ax)), kp=kp, force_limit=force_limit, ctrlrange=lo_hi,
                          damping=float(damping), gravcomp=bool(gravcomp), mass=mass,
                          density=float(density), friction=tuple(fr), condim=int(condim),
                          solref=None if solref is None else tuple(solref),
                          solimp=None if solimp is None else tuple(solimp), priority=int(priority),
                          rgba=tuple(rgba), vertices=verts, faces=faces)
        self.rigid.append(obj)
        return obj

    def add_box(self, name: str, half_size, **kwargs) -> RigidObject:
        """A box of half-extents ``half_size`` (3,) [m]; other arguments as :meth:`add_rigid`."""
        return self.add_rigid("box", name=name, size=half_size, **kwargs)

    def add_sphere(self, name: str, radius: float, **kwargs) -> RigidObject:
        """A sphere of ``radius`` [m]; other arguments as :meth:`add_rigid`."""
        return self.add_rigid("sphere", name=name, size=[radius], **kwargs)

    def add_capsule(self, name: str, radius: float, half_length: float, **kwargs) -> RigidObject:
        """A capsule along its local z axis; other arguments as :meth:`add_rigid`."""
        return self.add_rigid("capsule", name=name, size=[radius, half_length], **kwargs)

    def add_mesh(self, name: str, mesh, *, scale: float = 1.0, **kwargs) -> RigidObject:
        """A rigid mesh (file or ``(vertices, faces)``); MuJoCo collides with its convex hull."""
        return self.add_rigid("mesh", name=name, mesh=mesh, scale=scale, **kwargs)

    def add_gripper(self, gripper: ParallelGripper | None = None, **kwargs) -> ParallelGripper:
        """Add a :class:`ParallelGripper` (given, or built from ``kwargs``)."""
        try:
            g = gripper if gripper is not None else ParallelGripper(**kwargs)
        except TypeError as exc:
            raise SceneError(f"gripper: {exc}") from exc
        g.validate()
        for n in g.part_names():
            self._claim(n, "gripper")
        self.grippers.append(g)
        return g

    @staticmethod
    def _load_mesh(mesh, name: str) -> tuple[np.ndarray, np.ndarray]:
        if isinstance(mesh, (str, os.PathLike)):
            from nvmg_warp.errors import InvalidMeshError
            from nvmg_warp.surface import load_surface

            try:
                v, f = load_surface(mesh)
            except InvalidMeshError as exc:
                raise SceneError(f"rigid object {name}: {exc}") from exc
        else:
            try:
                v, f = mesh
            except (TypeError, ValueError) as exc:
                raise SceneError(f"rigid object {name}: mesh must be a file or (vertices, faces)") from exc
        v = np.asarray(v, dtype=np.float64)
        f = np.asarray(f, dtype=np.int64)
        if v.ndim != 2 or v.shape[1:] != (3,) or len(v) < 4 or f.ndim != 2 or f.shape[1:] != (3,) or not len(f):
            raise SceneError(f"rigid object {name}: mesh needs >= 4 vertices (V,3) and faces (F,3), "
                             f"got {v.shape} and {f.shape}")
        if f.min() < 0 or f.max() >= len(v) or not np.isfinite(v).all():
            raise SceneError(f"rigid object {name}: mesh faces index outside its {len(v)} vertices, or NaN vertices")
        return v, f

    # ---------------------------------------------------------------- checks

    def _boxes(self) -> list[tuple[str, str, np.ndarray, np.ndarray]]:
        """(part name, group, lo, hi): parts of one group (a gripper) may touch each other."""
        out = [(s.name, s.name, *s.aabb()) for s in self.soft] + [(r.name, r.name, *r.aabb()) for r in self.rigid]
        for g in self.grippers:
            for part, (lo, hi) in zip(("palm", "left_pad", "right_pad"), g.pad_aabbs()):
                out.append((f"{g.name}_{part}", g.name, lo, hi))
        return out

    def validate(self) -> Scene:
        """Raise :class:`SceneError` for an empty scene or, with ``check_overlap``, overlapping parts.

        Parts overlap when their initial bounding boxes intersect (soft bodies count their contact
        radius; touching is allowed) or one starts below the floor. Returns ``self``.
        """
        if not (self.soft or self.rigid or self.grippers):
            raise SceneError(f"scene {self.name}: no bodies (add soft bodies, rigid objects or grippers)")
        if not self.check_overlap:
            return self
        boxes = self._boxes()
        pad = {s.name: contact_for_body(s.points, s.tets, s.material).radius for s in self.soft}
        tol = 1e-9
        for i, (a, ga, alo, ahi) in enumerate(boxes):
            ra = pad.get(a, 0.0)
            if self.floor and alo[2] - ra < -tol:
                what = "lowest point minus its contact radius" if ra else "lowest point"
                raise SceneError(f"{a} starts below the floor: its {what} is at z = {alo[2] - ra:.4g} m < 0 "
                                 "(raise its pos z)")
            for b, gb, blo, bhi in boxes[i + 1:]:
                if ga == gb:
                    continue  # parts of one gripper touch by design
                r = ra + pad.get(b, 0.0)
                depth = np.minimum(ahi, bhi) - np.maximum(alo, blo) + r
                if (depth > tol).all():
                    raise SceneError(f"{a} and {b} overlap at their initial placement (bounding boxes intersect by "
                                     f"{_vecs(np.round(depth, 6))} m in x y z, contact radii included); "
                                     "move one, or pass check_overlap=False")
        return self

    # ---------------------------------------------------------------- MJCF

    def timestep(self) -> float:
        """The scene's time step [s].

        ``options.timestep``, or else the smallest step that :func:`~nvmg_warp.export.mjcf.contact_for_body`
        chooses for any of the soft bodies (2 ms without soft bodies). Every flex's contact (solref
        time constant = 2 steps) is made for it.
        """
        if self.options.timestep is not None:
            if not self.options.timestep > 0:
                raise SceneError(f"timestep must be > 0 s, got {self.options.timestep!r}")
            return float(self.options.timestep)
        steps = [contact_for_body(s.points, s.tets, s.material).timestep for s in self.soft]
        return float(min(steps, default=0.002))

    def to_xml(self, msh_files: dict[str, str] | None = None, *, mesh_files: dict[str, str] | None = None) -> str:
        """MJCF text of the scene.

        Args:
            msh_files: Soft body name -> .msh path as written in the XML; bodies not in it are inlined
                (``type="direct"``), so ``to_xml()`` alone loads with ``mujoco.MjModel.from_xml_string``.
            mesh_files: Rigid mesh name -> surface file as written in the XML; others are inlined.
        """
        self.validate()
        opt = self.options
        dt = self.timestep()
        msh_files = msh_files or {}
        mesh_files = mesh_files or {}
        lo = np.min([b[2] for b in self._boxes()], axis=0)
        hi = np.max([b[3] for b in self._boxes()], axis=0)
        extent = float(np.linalg.norm(hi - lo))
        root, asset = scene_root(self.name, dt, opt, compiler={"angle": "degree"})
        for r in self.rigid:
            if r.kind != "mesh":
                continue
            if r.name in mesh_files:
                ET.SubElement(asset, "mesh", {"name": f"{r.name}_mesh", "file": mesh_files[r.name]})
            else:
                ET.SubElement(asset, "mesh", {"name": f"{r.name}_mesh", "vertex": _vecs(r.vertices),
                                              "face": " ".join(str(int(i)) for i in r.faces.ravel())})
        wb = ET.SubElement(root, "worldbody")
        centre = 0.5 * (lo + hi)
        ET.SubElement(wb, "light", {"pos": _vecs([centre[0], centre[1], hi[2] + 2 * max(extent, 0.3)]),
                                    "dir": "0 0 -1", "directional": "true"})
        if self.floor:
            fs = opt.floor_size if opt.floor_size is not None else max(1.0, 5 * extent)
            ET.SubElement(wb, "geom", {"name": "floor", "type": "plane", "size": _vecs([fs, fs, 0.1]),
                                       "material": "grid", "friction": _fmt(self.floor_friction)})
        d = max(extent, 0.05)
        ET.SubElement(wb, "camera", {"name": "side", "pos": _vecs(centre + np.array([0, -1.6 * d, 0.5 * d])),
                                     "xyaxes": "1 0 0 0 0.42 0.91"})
        for s in self.soft:
            wb.append(flexcomp_element(s.name, s.points, s.tets, file=msh_files.get(s.name), material=s.material,
                                       pos=s.pos, timestep=dt))
            _elastic3d_custom(root, s.name, s.material)
        acts = []
        for r in self.rigid:
            if r.joint == "fixed":
                ET.SubElement(wb, "geom", {**r.geom_attrs(), "pos": _vecs(r.pos), "quat": _vecs(r.quat)})
                continue
            grav = {"gravcomp": "1"} if r.gravcomp else {}
            b = ET.SubElement(wb, "body", {"name": r.name, "pos": _vecs(r.pos), "quat": _vecs(r.quat), **grav})
            if r.joint == "free":
                ET.SubElement(b, "freejoint", {"name": r.name})
            else:
                # the joint axis is given in the world frame; MuJoCo reads it in the body frame
                local = quat_to_matrix(r.quat).T @ np.asarray(r.axis)
                ET.SubElement(b, "joint", {"name": r.name, "type": "slide", "axis": _vecs(local),
                                           "damping": _fmt(r.damping)})
                if r.kp is not None:
                    a = {"name": r.name, "joint": r.name, "kp": _fmt(r.kp), "ctrlrange": _vecs(r.ctrlrange)}
                    if r.force_limit is not None:
                        a["forcerange"] = f"{_fmt(-r.force_limit)} {_fmt(r.force_limit)}"
                    acts.append(ET.Element("position", a))
            ET.SubElement(b, "geom", r.geom_attrs())
        for g in self.grippers:
            body, a = g.elements()
            wb.append(body)
            acts += a
        if acts:
            ET.SubElement(root, "actuator").extend(acts)
        ET.indent(root, space="  ")
        return ET.tostring(root, encoding="unicode") + "\n"

    def compile(self):
        """The scene compiled by MuJoCo from :meth:`to_xml` (everything inline): ``mujoco.MjModel``."""
        try:
            return load_model(xml=self.to_xml())
        except ValueError as exc:
            raise ExportError(f"MuJoCo rejects scene {self.name}: {str(exc).strip()}") from exc

    def write(self, directory: str | os.PathLike, *, check_steps: int = 10) -> dict[str, Path]:
        """Write ``NAME.xml`` and ``BODY.msh`` per soft body (and ``OBJECT.stl`` per rigid mesh).

        Every file is written into a temporary folder inside ``directory``; the XML is loaded from
        there by MuJoCo and stepped ``check_steps`` times (if MuJoCo is installed); only then are the
        files moved into ``directory`` (the XML last). A failure leaves no new file behind.

        Args:
            directory: Output folder (created).
            check_steps: MuJoCo steps of the check (0: load only; needs the ``mujoco`` package).

        Returns:
            Mapping ``"xml"`` -> XML path, and each soft body / rigid mesh name -> its file.

        Raises:
            SceneError: Invalid scene (:meth:`validate`).
            ExportError: A file failed to write, or MuJoCo rejects the scene or goes non-finite.
        """
        from nvmg_warp.export import export
        from nvmg_warp.mesh import TetMesh, boundary_faces

        from .mjcf import check_msh_for_mujoco

        self.validate()
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{self.name}.", dir=out))
        try:
            files: dict[str, str] = {}
            for s in self.soft:
                p = tmp / f"{s.name}.msh"
                export(TetMesh(s.points, s.tets, boundary_faces(s.tets)), p, "gmsh")
                check_msh_for_mujoco(p)
                files[s.name] = p.name
            meshes: dict[str, str] = {}
            for r in self.rigid:
                if r.kind == "mesh":
                    import trimesh

                    p = tmp / f"{r.name}.stl"
                    trimesh.Trimesh(r.vertices, r.faces, process=False).export(p)
                    meshes[r.name] = p.name
            xml = tmp / f"{self.name}.xml"
            if xml.stem in files or any(Path(m).stem == xml.stem and m.endswith(".xml") for m in meshes.values()):
                raise SceneError(f"scene name {self.name!r} collides with a body file name")
            xml.write_text(self.to_xml(files, mesh_files=meshes), encoding="utf-8")
            self._check(xml, check_steps)
            paths: dict[str, Path] = {}
            for n, f in [*files.items(), *meshes.items()]:
                os.replace(tmp / f, out / f)
                paths[n] = out / f
            os.replace(xml, out / xml.name)
            paths["xml"] = out / xml.name
            return paths
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    @staticmethod
    def _check(xml: Path, steps: int) -> None:
        try:
            import mujoco
        except ModuleNotFoundError:
            return
        try:
            model = load_model(xml)
        except ValueError as exc:
            raise ExportError(f"MuJoCo rejects the scene {xml.name}: {str(exc).strip()}") from exc
        if not np.isfinite(model.flex_stiffness).all():
            raise ExportError(f"{xml.name}: non-finite flex stiffness (degenerate tets)")
        data = mujoco.MjData(model)
        for _ in range(int(steps)):
            mujoco.mj_step(model, data)
        if not (np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()):
            raise ExportError(f"{xml.name}: the state goes non-finite within {steps} MuJoCo steps")

    # ---------------------------------------------------------------- compiled-model helpers

    @staticmethod
    def flex_vertices(model, data, name: str) -> np.ndarray:
        """Current world positions [m] of the vertices of soft body ``name``, (V,3) f64 (a copy)."""
        import mujoco

        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, name)
        if i < 0:
            raise SceneError(f"model has no soft body {name!r}")
        adr, n = int(model.flex_vertadr[i]), int(model.flex_vertnum[i])
        return data.flexvert_xpos[adr: adr + n].copy()


# ----------------------------------------------------------------------------------------- TOML spec

_SCENE_KEYS = {"name", "timestep", "iterations", "solver", "gravity", "floor", "floor_friction", "check_overlap"}
_SOLVERS = ("CG", "Newton")
_SOFT_KEYS = {"name", "source", "scale", "size", "up", "target_tets", "resolution", "pos", "quat", "euler", "origin",
              "seed", "deform", "material", "contact"}
_MATERIAL_KEYS = {"young", "poisson", "density", "mass", "damping", "dof", "elastic3d"}
_CONTACT_KEYS = {"friction", "solref", "solimp", "margin", "radius", "condim", "selfcollide", "priority"}
_RIGID_KEYS = {"name", "type", "size", "pos", "quat", "euler", "joint", "axis", "kp", "force_limit", "ctrlrange",
               "damping", "gravcomp", "mass", "density", "friction", "condim", "solref", "solimp", "priority", "rgba",
               "mesh", "scale"}
_GRIPPER_KEYS = set(ParallelGripper.__dataclass_fields__)


def _unknown(table: dict, allowed: set[str], where: str) -> None:
    bad = sorted(set(table) - allowed)
    if bad:
        raise SceneError(f"{where}: unknown key{'s' if len(bad) > 1 else ''} {', '.join(map(repr, bad))}; "
                         f"allowed: {', '.join(sorted(allowed))}")


def _resolve(base: Path, p: str) -> Path:
    q = Path(p).expanduser()
    return q if q.is_absolute() else base / q


def scene_from_spec(spec: dict, *, base_dir: str | os.PathLike = ".", device: str | None = None,
                    log=None, seed: int = 0) -> Scene:
    """Build a :class:`Scene` from a parsed TOML/JSON spec (see :func:`load_scene_toml` for the format).

    Args:
        spec: The parsed document.
        base_dir: Folder that relative ``source``/``mesh`` paths are resolved against.
        device: Warp device for meshing soft bodies.
        log: Optional ``callable(str)`` told about each body as it is meshed.
        seed: Meshing seed of soft bodies that set none.
    """
    from nvmg_warp.errors import NvmgError
    from nvmg_warp.pipeline import generate_sim_body

    if not isinstance(spec, dict):
        raise SceneError("scene spec must be a table")
    _unknown(spec, {"scene", "soft", "rigid", "gripper"}, "scene spec")
    base = Path(base_dir)
    head = spec.get("scene", {})
    _unknown(head, _SCENE_KEYS, "[scene]")
    opt = SceneOptions()
    if head.get("solver", "CG") not in _SOLVERS:
        raise SceneError(f"[scene] solver must be one of {', '.join(_SOLVERS)} (PGS does not run flex elasticity), "
                         f"got {head['solver']!r}")
    opt = replace(opt, **{k: (tuple(head[k]) if k == "gravity" else head[k])
                          for k in ("timestep", "iterations", "solver", "gravity") if k in head})
    scene = Scene(name=head.get("name", "scene"), options=opt, floor=bool(head.get("floor", True)),
                  floor_friction=float(head.get("floor_friction", 1.0)),
                  check_overlap=bool(head.get("check_overlap", True)))
    # every table and key is checked before any body is meshed: bad input fails at once
    softs = []
    for i, s in enumerate(_tables(spec, "soft")):
        where = f"[[soft]] #{i + 1}"
        _unknown(s, _SOFT_KEYS, where)
        if "source" not in s:
            raise SceneError(f"{where}: needs source = a surface file (OBJ/STL/PLY/...), voxel file or category")
        mat_t, con_t = s.get("material", {}), s.get("contact", {})
        _unknown(mat_t, _MATERIAL_KEYS, f"{where} material")
        _unknown(con_t, _CONTACT_KEYS, f"{where} contact")
        fields_ = {k: (tuple(v) if isinstance(v, list) else v) for k, v in {**mat_t, **con_t}.items()}
        try:
            mat = FlexMaterial().with_(**fields_).validate()
        except (ValueError, TypeError) as exc:
            raise SceneError(f"{where}: {exc}") from exc
        if "scale" in s and "size" in s:
            raise SceneError(f"{where}: give scale or size, not both")
        src = s["source"]
        name = _check_name(s.get("name") or Path(str(src)).stem, f"{where} soft body")
        if name in [n for n, *_ in softs]:
            raise SceneError(f"duplicate name {name!r}: every body in a scene needs its own name")
        if s.get("origin", "bottom") not in ORIGINS:
            raise SceneError(f"{where}: origin must be one of {', '.join(ORIGINS)}, got {s['origin']!r}")
        _vec3(s.get("pos", (0.0, 0.0, 0.0)), f"{where}: pos")
        _orientation(s.get("quat"), s.get("euler"), where)
        softs.append((name, where, s, mat))
    for i, r in enumerate(_tables(spec, "rigid")):
        where = f"[[rigid]] #{i + 1}"
        _unknown(r, _RIGID_KEYS, where)
        if "type" not in r or "name" not in r:
            raise SceneError(f"{where}: needs name and type (one of {', '.join(RIGID_KINDS)})")
        mesh = r.get("mesh")
        if isinstance(mesh, str):
            mesh = str(_resolve(base, mesh))
        try:
            _add_rigid_from_table(scene, r, mesh)
        except (TypeError, ValueError) as exc:
            if isinstance(exc, SceneError):
                raise
            raise SceneError(f"{where} ({r['name']}): {exc}") from exc
    for i, g in enumerate(_tables(spec, "gripper")):
        _unknown(g, _GRIPPER_KEYS, f"[[gripper]] #{i + 1}")
        try:
            scene.add_gripper(ParallelGripper(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in g.items()}))
        except (TypeError, ValueError) as exc:
            if isinstance(exc, SceneError):
                raise
            raise SceneError(f"[[gripper]] #{i + 1}: {exc}") from exc
    for name, where, s, mat in softs:
        if name in scene.names():
            raise SceneError(f"duplicate name {name!r}: every body in a scene needs its own name")
    for name, where, s, mat in softs:
        src = s["source"]
        src_path = _resolve(base, src)
        source = str(src_path) if src_path.exists() or Path(src).suffix else src
        # only what the spec sets is passed on: an unset scale keeps the library's unit check
        # (a body over 10 m or 1 t without scale/size is refused)
        kwargs = {k: s[k] for k in ("resolution", "target_tets", "scale", "size", "up") if k in s}
        try:
            if Path(source).suffix.lower() in TET_SUFFIXES:
                extra = sorted(set(kwargs) - {"scale", "size"}) + (["deform"] if "deform" in s else [])
                if extra:
                    raise SceneError(f"{', '.join(extra)}: a tet mesh source is used as it is (only scale or size)")
                if log is not None:
                    log(f"reading {name} from {src}")
                body = load_tet_body(source, name=name, material=mat, scale=kwargs.get("scale"),
                                     size=kwargs.get("size"))
            else:
                if log is not None:
                    log(f"meshing {name} from {src}")
                body = generate_sim_body(source, device=device, seed=int(s.get("seed", seed)),
                                         deform=bool(s.get("deform", True)), name=name, material=mat, **kwargs)
        except (TypeError, ValueError, NvmgError) as exc:  # name the body whose settings failed
            raise SceneError(f"{where} ({name}): {exc}") from exc
        scene.add_soft(body, name=name, pos=s.get("pos", (0.0, 0.0, 0.0)), quat=s.get("quat"), euler=s.get("euler"),
                       origin=s.get("origin", "bottom"), material=mat)
    return scene.validate()


def load_tet_body(path: str | os.PathLike, *, name: str | None = None, material: FlexMaterial | None = None,
                  scale: float | None = None, size: float | None = None):
    """A :class:`~nvmg_warp.sim.SimBody` from a finished tet mesh file (any meshio volume format).

    The tets are used as they are (no remeshing): welded, the largest face-connected part kept and
    slivers refused (:func:`~nvmg_warp.topology.prepare_sim_mesh`). Files storing every tet with the
    opposite orientation are flipped; mixed orientations are refused.

    Args:
        path: .msh / .vtu / .mesh / .inp ... file.
        name: Body name; default the file stem (up to its first dot).
        material: Material; default :class:`~nvmg_warp.export.mjcf.FlexMaterial`.
        scale: Factor from the file's units to metres.
        size: Rescale so the longest bounding-box side is ``size`` metres (after ``scale``).

    Raises:
        InvalidMeshError: Unreadable file, no tets, mixed orientation; InvertedTetError: slivers.
    """
    from nvmg_warp.errors import InvalidMeshError
    from nvmg_warp.mesh import signed_volumes
    from nvmg_warp.mesh_io import load_tet_mesh
    from nvmg_warp.sim import SimBody
    from nvmg_warp.topology import prepare_sim_mesh

    path = Path(path)
    tm = load_tet_mesh(path)
    p = np.asarray(tm.points, dtype=np.float64)
    t = np.asarray(tm.tets, dtype=np.int64)
    for what, v in (("scale", scale), ("size", size)):
        if v is not None and not (isinstance(v, (int, float)) and v > 0):
            raise SceneError(f"{path.name}: {what} must be > 0, got {v!r}")
    if scale is not None:
        p = p * float(scale)
    if size is not None:
        lo = p.min(0)
        p = lo + (p - lo) * (float(size) / float((p.max(0) - lo).max()))
    vol = signed_volumes(p, t)
    if (vol < 0).all():
        t = t[:, [0, 2, 1, 3]]
    elif (vol < 0).any() and (vol > 0).any():
        raise InvalidMeshError(f"{path}: {int((vol < 0).sum())} of {len(t)} tets have the opposite orientation "
                               "of the others (inverted elements)")
    mesh, info = prepare_sim_mesh(p, t)
    return SimBody(mesh.points, mesh.tets, mesh.surface_faces, quality={"preparation": info},
                   material=material or FlexMaterial(), name=name or path.name.split(".")[0],
                   meta={"source_kind": "tets", "source": str(path)})


def _add_rigid_from_table(scene: Scene, r: dict, mesh) -> RigidObject:
    """One ``[[rigid]]`` table (keys already checked) added to ``scene``."""
    return scene.add_rigid(r["type"], name=r["name"], size=r.get("size"), pos=r.get("pos", (0.0, 0.0, 0.0)),
                           quat=r.get("quat"), euler=r.get("euler"), joint=r.get("joint", "free"),
                           axis=r.get("axis", (0.0, 0.0, 1.0)), kp=r.get("kp"), force_limit=r.get("force_limit"),
                           ctrlrange=r.get("ctrlrange", (-1.0, 1.0)), damping=float(r.get("damping", 0.0)),
                           gravcomp=bool(r.get("gravcomp", False)),
                           mass=r.get("mass"), density=float(r.get("density", 1000.0)),
                           friction=r.get("friction", (1.0, 0.005, 0.0001)), condim=int(r.get("condim", 3)),
                           solref=r.get("solref"), solimp=r.get("solimp"), priority=int(r.get("priority", 0)),
                           rgba=r.get("rgba", (0.6, 0.6, 0.65, 1.0)), mesh=mesh, scale=float(r.get("scale", 1.0)))


def _tables(spec: dict, key: str) -> list[dict]:
    v = spec.get(key, [])
    if isinstance(v, dict):
        v = [v]
    if not isinstance(v, list) or not all(isinstance(t, dict) for t in v):
        raise SceneError(f"{key}: expected [[{key}]] tables")
    return v


def load_scene_toml(path: str | os.PathLike, *, device: str | None = None, log=None, seed: int = 0) -> Scene:
    """Read a scene spec (TOML) and mesh its soft bodies.

    Format (every key optional unless marked; unknown tables and keys are errors)::

        [scene]                       # name, timestep [s], iterations, gravity, floor, floor_friction,
        name = "grasp"                #   check_overlap, solver ("CG"; "Newton" for contact-rich grasps)
        [[soft]]                      # one per soft body
        source = "bunny.obj"          # required: surface/voxel file (relative to this file), category, or
                                      #   a finished tet mesh (.msh/.vtu/.mesh/.inp: used as is)
        size = 0.07                   # longest side [m]  (or scale = input units -> m); up = "y"
        target_tets = 1000            # or resolution
        pos = [0, 0, 0]               # where origin goes [m]
        euler = [0, 0, 90]            # degrees, x-y-z intrinsic (or quat = [w, x, y, z])
        origin = "bottom"             # bottom | center | centroid | input
        material = {young = 2e5, poisson = 0.3, density = 1000, damping = 1e-3}   # or mass [kg]
        contact = {friction = 1.0}    # friction, solref, solimp, margin, radius, condim, selfcollide
        [[rigid]]                     # type: box sphere capsule cylinder ellipsoid mesh
        name = "block"                # required
        type = "box"
        size = [0.02, 0.02, 0.02]     # MuJoCo size: half-extents / radius / (radius, half_length)
        pos = [0.1, 0, 0.02]
        joint = "free"                # free | fixed | slide (axis, kp, force_limit, ctrlrange, damping,
                                      #   gravcomp); mass, density, friction, condim, solref, solimp,
                                      #   priority, rgba, mesh (file), scale
        [[gripper]]                   # ParallelGripper fields: name, pos, yaw, opening, pad_size,
        pos = [0, 0, 0.03]            #   finger_force, lift_force, ...

    Args:
        path: The TOML file.
        device: Warp device for meshing.
        log: Optional ``callable(str)`` for progress lines.
        seed: Meshing seed of soft bodies that set none.
    """
    from nvmg_warp.config import loads_toml

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise SceneError(f"{path}: no such scene file") from exc
    try:
        spec = loads_toml(text)
    except ConfigError as exc:
        raise SceneError(f"{path}: not valid TOML ({exc})") from exc
    return scene_from_spec(spec, base_dir=path.parent, device=device, log=log, seed=seed)
