"""A Panda arm drawn in the console's scene from its URDF, posed from joint angles.

One scene frame per URDF joint, nested along the kinematic chain, each link's meshes in its
link's frame, from the arm's model (``app.urdf.ArmModel``, which the Foxglove stream poses the
same way). Posing the arm sets only the frames of the joints that moved, so an arm at rest costs
nothing and a moving one a handful of small messages (``viser.extras.ViserUrdf``'s ``update_cfg``
recomputes every link from the base and resends all of them). Built from viser's public scene
API only.
"""

from __future__ import annotations

import numpy as np
import viser
from scipy.spatial.transform import Rotation

from app.urdf import ArmModel, panda_model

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
        model: ArmModel | None = None,
        colour: tuple[float, float, float] | None = None,
        opacity: float = 1.0,
        visible: bool = True,
    ):
        model = model or panda_model()
        self.name = name
        self.root = scene.add_frame(
            name, position=base[:3, 3], wxyz=to_wxyz(base[:3, :3]), show_axes=False, visible=visible
        )
        self.paths = {model.base_link: name}
        """{link: the scene path of its frame}."""
        self._joints = model.joints
        self._frames: dict[str, viser.FrameHandle] = {}
        for j in model.joints:  # parents before children
            path = self.paths[j.child] = f"{self.paths[j.parent]}/{j.child}"
            p, R = j.transform(j.offset)
            self._frames[j.child] = scene.add_frame(path, position=p, wxyz=to_wxyz(R), show_axes=False)
        self._moving = [j for j in self._joints if j.source is not None]
        for m in model.meshes:  # each mesh in its link's frame
            path = f"{self.paths[m.link]}/{m.name}"
            if colour is None:
                scene.add_mesh_trimesh(path, m.mesh)
            else:
                scene.add_mesh_simple(path, m.vertices, m.faces, color=colour, opacity=opacity)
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
            p, R = j.transform(j.value(q))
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
