"""A Panda arm drawn in the console's scene from its URDF, posed from joint angles.

One scene frame per URDF joint, nested along the kinematic chain, each link's meshes in its
link's frame: a revolute joint's frame is its origin turned about its axis, a prismatic one's its
origin slid along it. Posing the arm sets only the frames of the joints that moved, so an arm at
rest costs nothing and a moving one a handful of small messages (``viser.extras.ViserUrdf``'s
``update_cfg`` recomputes every link from the base and resends all of them). Built from
yourdfpy's public model and viser's public scene API only.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass

import numpy as np
import viser
import yourdfpy
from scipy.spatial.transform import Rotation

from app.sim.cell import coarse_panda_urdf
from app.sim.kinematics import PANDA_URDF

FINGER_OPEN = 0.04
"""Finger joint of an open Panda gripper, metres (each finger; closed: 0)."""
MOVED = 1e-6
"""A joint that moved less than this since it was last drawn (radians or metres) is not sent again."""


def to_wxyz(R: np.ndarray) -> np.ndarray:
    """A rotation matrix (3, 3) as viser's scalar-first quaternion (4,)."""
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


def from_wxyz(q: np.ndarray) -> np.ndarray:
    """viser's scalar-first quaternion (4,) as a rotation matrix (3, 3)."""
    w, x, y, z = q
    return Rotation.from_quat([x, y, z, w]).as_matrix()


@dataclass(frozen=True)
class _Joint:
    """A URDF joint as drawn: its child link, the scene path of the child's frame, its origin
    (4, 4) in the parent's frame, its axis (3,) and type, and where its value comes from:
    ``value = multiplier * q[source] + offset`` (a mimic joint follows another; source None:
    fixed)."""

    child: str
    path: str
    origin: np.ndarray
    axis: np.ndarray
    kind: str
    source: int | None
    multiplier: float = 1.0
    offset: float = 0.0

    def transform(self, value: float) -> tuple[np.ndarray, np.ndarray]:
        """The child's frame in the parent's at this joint value: position (3,) and rotation (3, 3)."""
        t, R = self.origin[:3, 3], self.origin[:3, :3]
        if self.kind == "prismatic":
            return t + R @ (self.axis * value), R
        if self.kind in ("revolute", "continuous"):
            return t, R @ Rotation.from_rotvec(self.axis * value).as_matrix()
        return t, R


@functools.cache
def panda_urdf() -> yourdfpy.URDF:
    """The cell's Panda (``app.sim.cell.coarse_panda_urdf``) with its meshes, loaded once."""
    root = os.path.dirname(PANDA_URDF)

    def meshes(fname: str) -> str:
        return fname.replace("package://", root + os.sep)

    return yourdfpy.URDF.load(coarse_panda_urdf(), filename_handler=meshes, load_meshes=True)


class ArmDrawing:
    """One arm in the scene at ``name`` (a scene path), its base at ``base`` (4, 4) world from
    base. colour: (r, g, b) in [0, 1] and opacity for a flat-coloured arm (None: the meshes' own
    colours). q of :meth:`update`: the URDF's actuated joints, (8,) for the Panda: 7 arm joints,
    radians, then the finger, metres."""

    def __init__(
        self,
        scene: viser.SceneApi,
        name: str,
        base: np.ndarray,
        *,
        urdf: yourdfpy.URDF | None = None,
        colour: tuple[float, float, float] | None = None,
        opacity: float = 1.0,
        visible: bool = True,
    ):
        urdf = urdf or panda_urdf()
        self.name = name
        self.root = scene.add_frame(
            name, position=base[:3, 3], wxyz=to_wxyz(base[:3, :3]), show_axes=False, visible=visible
        )
        actuated = list(urdf.actuated_joint_names)
        self.paths = {urdf.base_link: name}
        """{link: the scene path of its frame}."""
        self._joints: list[_Joint] = []
        self._frames: dict[str, viser.FrameHandle] = {}
        pending = [urdf.base_link]
        while pending:  # parents before children
            parent = pending.pop(0)
            for j in urdf.joint_map.values():
                if j.parent != parent:
                    continue
                source, mult, offset = j.name, 1.0, 0.0
                if j.mimic is not None:
                    source, mult, offset = (
                        j.mimic.joint,
                        float(j.mimic.multiplier),
                        float(j.mimic.offset or 0),
                    )
                moving = j.type in ("revolute", "continuous", "prismatic") and source in actuated
                joint = _Joint(
                    child=j.child,
                    path=f"{self.paths[parent]}/{j.child}",
                    origin=np.eye(4) if j.origin is None else np.asarray(j.origin, float),
                    axis=np.asarray(j.axis if j.axis is not None else (1.0, 0.0, 0.0), float),
                    kind=j.type,
                    source=actuated.index(source) if moving else None,
                    multiplier=mult,
                    offset=offset,
                )
                self.paths[j.child] = joint.path
                p, R = joint.transform(offset if moving else 0.0)
                self._frames[j.child] = scene.add_frame(
                    joint.path, position=p, wxyz=to_wxyz(R), show_axes=False
                )
                self._joints.append(joint)
                pending.append(j.child)
        self._moving = [j for j in self._joints if j.source is not None]
        geometry = urdf.scene.geometry
        parents = urdf.scene.graph.transforms.parents
        for node, mesh in geometry.items():  # each mesh in its link's frame
            link = parents[node]
            placed = mesh.copy()
            placed.apply_transform(urdf.get_transform(node, link))
            path = f"{self.paths[link]}/{node}"
            if colour is None:
                scene.add_mesh_trimesh(path, placed)
            else:
                scene.add_mesh_simple(path, placed.vertices, placed.faces, color=colour, opacity=opacity)
        self.q: np.ndarray | None = None
        """The configuration drawn last (None: not posed yet)."""

    @property
    def visible(self) -> bool:
        return self.root.visible

    @visible.setter
    def visible(self, value: bool) -> None:
        self.root.visible = value

    def update(self, q: np.ndarray) -> None:
        """Pose the arm at q (see the class docstring); only the joints that moved are sent."""
        q = np.asarray(q, float)
        for j in self._moving:
            assert j.source is not None
            if self.q is not None and abs(q[j.source] - self.q[j.source]) <= MOVED:
                continue
            p, R = j.transform(j.multiplier * q[j.source] + j.offset)
            frame = self._frames[j.child]
            if j.kind == "prismatic":
                frame.position = p
            else:
                frame.wxyz = to_wxyz(R)
        self.q = q.copy()

    def link_pose(self, link: str) -> np.ndarray:
        """(4, 4) world from ``link`` as drawn: the scene frames' poses composed from the base."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = from_wxyz(self.root.wxyz), self.root.position
        chain = self.paths[link][len(self.name) + 1 :].split("/") if link in self._frames else []
        for child in chain:
            frame = self._frames[child]
            local = np.eye(4)
            local[:3, :3], local[:3, 3] = from_wxyz(frame.wxyz), frame.position
            T = T @ local
        return T
