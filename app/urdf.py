"""An arm's URDF as a tree of joints: each link's frame from the joint values, each link's meshes.

A revolute joint's child frame is its origin turned about its axis, a prismatic one's its origin
slid along it, a fixed one's its origin; a mimic joint follows the joint it names
(``value = multiplier * q[source] + offset``). Built from yourdfpy's public model. The console
draws the arms from it (``app.console.arms``) and streams them to Foxglove
(``app.console.foxglove``); both name a link's frame ``<arm>/<link>``.

Units: metres and radians; (4, 4) homogeneous transforms, parent from child.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import trimesh
import yourdfpy

from app.cell import JointState
from app.sim.cell import coarse_panda_urdf
from app.sim.kinematics import PANDA_URDF
from server.topics import Mesh, Transform

FloatArray = npt.NDArray[np.float64]
ARM_COLOR = (0.86, 0.86, 0.88, 1.0)
"""The arms' colour in the Foxglove stream (RGBA in [0, 1]): the Panda's white."""


def axis_rotation(axis: npt.ArrayLike, angle: npt.ArrayLike) -> FloatArray:
    """Rotations by ``angle`` radians about unit ``axis`` (Rodrigues' formula): (3,) and a scalar
    give (3, 3); (J, 3) and (J,) give (J, 3, 3)."""
    a = np.asarray(axis, float)
    theta = np.asarray(angle, float)[..., None, None]
    K = np.zeros((*a.shape[:-1], 3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -a[..., 2], a[..., 1], -a[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = a[..., 2], -a[..., 1], a[..., 0]
    return np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * (K @ K)


@dataclass(frozen=True)
class Joint:
    """A URDF joint: its parent and child links, origin (4, 4) in the parent's frame, axis (3,)
    and type, and where its value comes from (``source``: an index into the configuration q;
    None: fixed, or a joint that does not move)."""

    parent: str
    child: str
    origin: FloatArray
    axis: FloatArray
    kind: str
    source: int | None
    multiplier: float = 1.0
    offset: float = 0.0

    def value(self, q: npt.ArrayLike) -> float:
        """The joint's value at configuration q (its rest value, ``offset``, when it does not move)."""
        if self.source is None:
            return self.offset
        return self.multiplier * float(np.asarray(q, float)[self.source]) + self.offset

    def transform(self, value: float) -> tuple[FloatArray, FloatArray]:
        """The child's frame in the parent's at this joint value: position (3,), rotation (3, 3)."""
        t, R = self.origin[:3, 3], self.origin[:3, :3]
        if self.kind == "prismatic":
            return t + R @ (self.axis * value), R
        if self.kind in ("revolute", "continuous"):
            return t, R @ axis_rotation(self.axis, value)
        return t, R

    def matrix(self, value: float) -> FloatArray:
        """:meth:`transform` as a (4, 4) matrix."""
        T = np.eye(4)
        T[:3, 3], T[:3, :3] = self.transform(value)
        return T


@dataclass(frozen=True)
class LinkMesh:
    """A mesh of a link (named ``name`` in the URDF's scene), placed in the link's frame, metres;
    ``mesh`` keeps its materials."""

    link: str
    name: str
    mesh: trimesh.Trimesh

    @property
    def vertices(self) -> FloatArray:
        """(V, 3) metres, link frame."""
        return np.asarray(self.mesh.vertices, float)

    @property
    def faces(self) -> npt.NDArray[np.int64]:
        """(F, 3) vertex indices."""
        return np.asarray(self.mesh.faces, np.int64)


@dataclass(frozen=True)
class ArmModel:
    """An arm's fixed description: its base link, its joints (parents before children), the
    actuated joints' names (the configuration q's order) and each link's meshes."""

    base_link: str
    joints: tuple[Joint, ...]
    actuated: tuple[str, ...]
    meshes: tuple[LinkMesh, ...]

    @staticmethod
    def of(urdf: yourdfpy.URDF) -> ArmModel:
        """The model of a loaded URDF (with its meshes, ``load_meshes=True``)."""
        actuated = list(urdf.actuated_joint_names)
        joints: list[Joint] = []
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
                joints.append(
                    Joint(
                        parent=parent,
                        child=j.child,
                        origin=np.eye(4) if j.origin is None else np.asarray(j.origin, float),
                        axis=np.asarray(j.axis if j.axis is not None else (1.0, 0.0, 0.0), float),
                        kind=j.type,
                        source=actuated.index(source) if moving else None,
                        multiplier=mult,
                        offset=offset,
                    )
                )
                pending.append(j.child)
        meshes = []
        parents = urdf.scene.graph.transforms.parents
        for node, mesh in urdf.scene.geometry.items():
            link = parents[node]
            placed = mesh.copy()
            placed.apply_transform(urdf.get_transform(node, link))
            meshes.append(LinkMesh(link, node, placed))
        return ArmModel(urdf.base_link, tuple(joints), tuple(actuated), tuple(meshes))

    @property
    def links(self) -> tuple[str, ...]:
        return (self.base_link, *(j.child for j in self.joints))

    @functools.cached_property
    def _arrays(self) -> tuple[FloatArray, ...]:
        """The joints as arrays: origins (J, 4, 4), axes (J, 3), sources (J,) (-1: none),
        multipliers, offsets, revolute and prismatic masks (J,)."""
        js = self.joints
        return (
            np.array([j.origin for j in js]),
            np.array([j.axis for j in js]),
            np.array([-1 if j.source is None else j.source for j in js]),
            np.array([j.multiplier for j in js]),
            np.array([j.offset for j in js]),
            np.array([j.kind in ("revolute", "continuous") for j in js], float),
            np.array([j.kind == "prismatic" for j in js], float),
        )

    def locals(self, q: npt.ArrayLike) -> FloatArray:
        """(J, 4, 4): each joint's child frame in its parent's at configuration q (as
        :meth:`Joint.matrix`, all at once)."""
        origins, axes, sources, mult, offset, revolute, prismatic = self._arrays
        qq = np.asarray(q, float)
        values = np.where(sources >= 0, mult * qq[np.maximum(sources, 0)] + offset, offset)
        motion = np.zeros((len(values), 4, 4))
        motion[:, :3, :3] = axis_rotation(axes, values * revolute)
        motion[:, :3, 3] = axes * (values * prismatic)[:, None]
        motion[:, 3, 3] = 1.0
        return origins @ motion

    def transforms(
        self, q: npt.ArrayLike, base: npt.ArrayLike, *, world: str, prefix: str
    ) -> list[Transform]:
        """Every link's frame at configuration q: the base link in ``world`` at ``base`` (4, 4),
        each other link in its parent's frame; frames named ``<prefix>/<link>``."""
        out = [Transform(world, f"{prefix}/{self.base_link}", np.asarray(base, float))]
        for j, T in zip(self.joints, self.locals(q), strict=True):
            out.append(Transform(f"{prefix}/{j.parent}", f"{prefix}/{j.child}", T))
        return out

    def link_meshes(self, *, prefix: str, color: tuple[float, float, float, float] = ARM_COLOR) -> list[Mesh]:
        """Each link's meshes joined into one, in the frame ``<prefix>/<link>``."""
        out = []
        for link in self.links:
            parts = [m for m in self.meshes if m.link == link]
            if not parts:
                continue
            starts = np.cumsum([0] + [len(m.vertices) for m in parts[:-1]])
            vertices = np.concatenate([m.vertices for m in parts])
            faces = np.concatenate([m.faces + s for m, s in zip(parts, starts, strict=True)])
            out.append(Mesh(f"{prefix}/{link}", f"{prefix}/{link}", vertices, faces, color))
        return out


def configuration(js: JointState) -> FloatArray:
    """A Panda's joint state as its URDF's configuration (8,): 7 joints, then each finger's travel."""
    return np.concatenate([js.positions, [js.gripper_width / 2]])


@functools.cache
def panda_urdf() -> yourdfpy.URDF:
    """The cell's Panda (``app.sim.cell.coarse_panda_urdf``) with its meshes, loaded once."""
    root = os.path.dirname(PANDA_URDF)

    def meshes(fname: str) -> str:
        return fname.replace("package://", root + os.sep)

    return yourdfpy.URDF.load(coarse_panda_urdf(), filename_handler=meshes, load_meshes=True)


@functools.cache
def panda_model() -> ArmModel:
    """:class:`ArmModel` of :func:`panda_urdf`, built once."""
    return ArmModel.of(panda_urdf())


def link_frames(model: ArmModel, q: npt.ArrayLike, base: npt.ArrayLike) -> dict[str, FloatArray]:
    """{link: (4, 4) world from link} at configuration q, the base link at ``base``."""
    frames = {model.base_link: np.asarray(base, float)}
    for j, T in zip(model.joints, model.locals(q), strict=True):
        frames[j.child] = frames[j.parent] @ T
    return frames
