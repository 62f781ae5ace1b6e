"""PyBullet rendering of a house spec: the only module that imports pybullet.

Bodies are visual only (no collision shapes): collisions are decided on the spec's
footprints in `domains.geometry`, the same numbers these bodies are built from.
Rendering is PyBullet's CPU TinyRenderer in a DIRECT client.
"""

from __future__ import annotations

import contextlib
import ctypes
import os

import numpy as np


@contextlib.contextmanager
def _quiet_stderr():
    """pybullet prints its build time from C at import; keep that line out of every command's output."""
    libc = ctypes.CDLL(None)
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            libc.fflush(None)
            os.dup2(null.fileno(), 2)
            yield
            libc.fflush(None)
    finally:
        os.dup2(saved, 2)
        os.close(saved)


with _quiet_stderr():
    import pybullet as p

from domains.geometry import Pose  # noqa: E402 - after pybullet, whose import banner the block above silences
from domains.semantic import FLOOR_ID, STRUCTURE_ID  # noqa: E402 - after pybullet, whose import banner the block above silences
from domains.sim import Camera, Frame, count_pixels, relabel  # noqa: E402 - after pybullet, whose import banner the block above silences
from domains.spec import House, ObjectSpec, Part  # noqa: E402 - after pybullet, whose import banner the block above silences

_YAW_AXIS_ROT = {"x": (0.0, np.pi / 2, 0.0), "y": (np.pi / 2, 0.0, 0.0), "z": (0.0, 0.0, 0.0)}


def _visual(client: int, part: Part) -> int:
    rgba = [*part.color, 1.0]
    if part.shape == "box":
        return p.createVisualShape(
            p.GEOM_BOX, halfExtents=[s / 2 for s in part.size], rgbaColor=rgba, physicsClientId=client
        )
    if part.shape == "sphere":
        return p.createVisualShape(
            p.GEOM_SPHERE, radius=part.size[0] / 2, rgbaColor=rgba, physicsClientId=client
        )
    length = {"x": part.size[0], "y": part.size[1], "z": part.size[2]}[part.axis]
    radius = {"x": part.size[1], "y": part.size[0], "z": part.size[0]}[part.axis] / 2
    return p.createVisualShape(
        p.GEOM_CYLINDER, radius=radius, length=length, rgbaColor=rgba, physicsClientId=client
    )


class PyBulletHouseSim:
    """NavSim over PyBullet's TinyRenderer."""

    def __init__(self, camera: Camera) -> None:
        self.camera = camera
        self._client = p.connect(p.DIRECT)
        self._body_to_object: dict[int, int] = {}
        self._parts: list[
            tuple[int, int, list[float]]
        ] = []  # (body, link, its own rgba) of every object part
        self._textures: list[int] | None = None  # material randomisation's textures, made on first use
        self._proj = p.computeProjectionMatrixFOV(
            camera.vfov_deg, 1.0, camera.near, camera.far, physicsClientId=self._client
        )

    def load(self, house: House) -> None:
        c = self._client
        p.resetSimulation(physicsClientId=c)
        self._textures = None  # a reset drops loaded textures with the bodies
        self._body_to_object = {}
        self._floors: list[int] = []  # body ids of the floors (the semantic frame's free-space class)
        for room in house.rooms:
            v = p.createVisualShape(
                p.GEOM_BOX,
                halfExtents=[(room.x1 - room.x0) / 2, (room.y1 - room.y0) / 2, 0.01],
                rgbaColor=[*room.floor_color, 1],
                physicsClientId=c,
            )
            self._floors.append(
                p.createMultiBody(
                    baseVisualShapeIndex=v,
                    basePosition=[(room.x0 + room.x1) / 2, (room.y0 + room.y1) / 2, -0.01],
                    physicsClientId=c,
                )
            )
            # A ceiling, so looking up sees a room and not the renderer's empty background.
            ceiling = [min(1.0, 0.15 + 0.9 * ch) for ch in room.wall_color]
            v = p.createVisualShape(
                p.GEOM_BOX,
                halfExtents=[(room.x1 - room.x0) / 2, (room.y1 - room.y0) / 2, 0.01],
                rgbaColor=[*ceiling, 1],
                physicsClientId=c,
            )
            p.createMultiBody(
                baseVisualShapeIndex=v,
                basePosition=[(room.x0 + room.x1) / 2, (room.y0 + room.y1) / 2, house.wall_height + 0.01],
                physicsClientId=c,
            )
        for w in house.walls:
            v = p.createVisualShape(
                p.GEOM_BOX,
                halfExtents=[(w.x1 - w.x0) / 2, (w.y1 - w.y0) / 2, w.height / 2],
                rgbaColor=[*w.color, 1],
                physicsClientId=c,
            )
            p.createMultiBody(
                baseVisualShapeIndex=v,
                basePosition=[(w.x0 + w.x1) / 2, (w.y0 + w.y1) / 2, w.height / 2],
                physicsClientId=c,
            )
        self._parts = []
        for obj in house.objects:
            body = self._build_object(obj)
            self._body_to_object[body] = obj.id
            # link -1 is the base
            self._parts += [(body, link - 1, [*part.color, 1.0]) for link, part in enumerate(obj.parts)]
        # Body id -> object id + 2 (floors FLOOR_ID + 2 = 0), once a house: `semantic` runs every step.
        self._semantic_ids = {
            b: o + 2 for b, o in {**self._body_to_object, **{f: FLOOR_ID for f in self._floors}}.items()
        }

    def _build_object(self, obj: ObjectSpec) -> int:
        """One multibody per object, a fixed link per part, so segmentation names the object."""
        c = self._client
        yaw = np.deg2rad(obj.yaw)
        rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        origin = np.asarray(obj.position)
        shapes, positions, orientations = [], [], []
        for part in obj.parts:
            shapes.append(_visual(c, part))
            positions.append((origin + rot @ np.asarray(part.offset)).tolist())
            ax, ay, az = _YAW_AXIS_ROT[part.axis] if part.shape == "cylinder" else (0.0, 0.0, 0.0)
            orientations.append(p.getQuaternionFromEuler([ax, ay, az + yaw]))
        base = positions[0]
        n = len(shapes) - 1
        return p.createMultiBody(
            baseVisualShapeIndex=shapes[0],
            basePosition=base,
            baseOrientation=orientations[0],
            linkMasses=[0.0] * n,
            linkCollisionShapeIndices=[-1] * n,
            linkVisualShapeIndices=shapes[1:],
            # Link frames are given relative to the base frame: undo the base rotation.
            linkPositions=[
                p.multiplyTransforms(*p.invertTransform(base, orientations[0]), q, o)[0]
                for q, o in zip(positions[1:], orientations[1:])
            ],
            linkOrientations=[
                p.multiplyTransforms(*p.invertTransform(base, orientations[0]), q, o)[1]
                for q, o in zip(positions[1:], orientations[1:])
            ],
            linkInertialFramePositions=[[0, 0, 0]] * n,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * n,
            linkParentIndices=[0] * n,
            linkJointTypes=[p.JOINT_FIXED] * n,
            linkJointAxis=[[0, 0, 1]] * n,
            physicsClientId=c,
        )

    def randomize_materials(self, rng: np.random.Generator | None) -> None:
        """Give every object one new colour and texture drawn from `rng` (procthor-rl's material
        randomisation, per object); None puts each part's own colour back, untextured."""
        c = self._client
        if rng is None:
            for body, link, rgba in self._parts:
                p.changeVisualShape(body, link, rgbaColor=rgba, textureUniqueId=-1, physicsClientId=c)
            return
        textures = self._material_textures()
        drawn: dict[int, tuple[list[float], int]] = {}
        for body, link, _ in self._parts:
            if body not in drawn:
                choice = int(rng.integers(len(textures) + 1))  # one in len+1: plain colour
                drawn[body] = (
                    [*rng.uniform(0.05, 0.95, 3).tolist(), 1.0],
                    textures[choice - 1] if choice else -1,
                )
            rgba, texture = drawn[body]
            p.changeVisualShape(body, link, rgbaColor=rgba, textureUniqueId=texture, physicsClientId=c)

    def _material_textures(self) -> list[int]:
        """Four grey procedural textures (stripes, checks, noise, dots) the colour tints: written once, as PyBullet loads files."""
        if self._textures is None:
            import tempfile

            from PIL import Image

            folder = tempfile.mkdtemp(prefix="transfer-textures-")
            y, x = np.mgrid[0:32, 0:32]
            noise = np.random.default_rng(20261225).uniform(0.55, 1.0, (32, 32))
            patterns = [
                0.6 + 0.4 * ((x // 4) % 2),
                0.6 + 0.4 * (((x // 8) + (y // 8)) % 2),
                noise,
                0.6 + 0.4 * (((x % 8) - 4) ** 2 + ((y % 8) - 4) ** 2 > 6),
            ]
            self._textures = []
            for i, pattern in enumerate(patterns):
                path = os.path.join(folder, f"texture-{i}.png")
                Image.fromarray((np.repeat(pattern[..., None], 3, axis=2) * 255).astype(np.uint8)).save(path)
                self._textures.append(p.loadTexture(path, physicsClientId=self._client))
        return self._textures

    def view_matrix(self, pose: Pose, turn_deg: int) -> list[float]:
        yaw, pitch = np.deg2rad(pose.heading * turn_deg), np.deg2rad(pose.horizon)
        eye = np.array([pose.x, pose.y, self.camera.height])
        fwd = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), -np.sin(pitch)])
        up = np.array([np.cos(yaw) * np.sin(pitch), np.sin(yaw) * np.sin(pitch), np.cos(pitch)])
        return p.computeViewMatrix(
            eye.tolist(), (eye + fwd).tolist(), up.tolist(), physicsClientId=self._client
        )

    def render(self, pose: Pose, turn_deg: int) -> Frame:
        """The RGB frame and, from the same pass (+2% of its time), its object ids per pixel."""
        res = self.camera.resolution
        rgba, seg = self._image(pose, turn_deg, res, segmentation=True)
        ids = relabel(np.asarray(seg, dtype=np.int64).reshape(res, res), self._body_to_object)
        return Frame(
            rgb=np.ascontiguousarray(np.asarray(rgba, dtype=np.uint8).reshape(res, res, 4)[:, :, :3]), ids=ids
        )

    def raw_render(self, pose: Pose, turn_deg: int) -> None:
        """The renderer's own call of `render`, without the frame conversion: what benchmarks time."""
        self._image(pose, turn_deg, self.camera.resolution, segmentation=True)

    def visible(self, pose: Pose, turn_deg: int) -> dict[int, int]:
        return count_pixels(self.segment(pose, turn_deg))

    def segment(self, pose: Pose, turn_deg: int) -> np.ndarray:
        res = self.camera.visibility_resolution
        bodies = np.asarray(self._image(pose, turn_deg, res, segmentation=True)[1], dtype=np.int64).reshape(
            res, res
        )
        return relabel(bodies, self._body_to_object)  # walls, floors, ceilings, background: -1

    def semantic(self, pose: Pose, turn_deg: int) -> tuple[np.ndarray, np.ndarray]:
        """(R, R) object ids (FLOOR_ID on floors, STRUCTURE_ID elsewhere) and depth in metres, at the frame's
        resolution, from one render: TinyRenderer fills its depth and segmentation buffers in the same pass."""
        res, cam = self.camera.resolution, self.camera
        _, _, _, zbuf, seg = self._image(pose, turn_deg, res, segmentation=True, everything=True)
        bodies = np.asarray(seg, dtype=np.int64).reshape(res, res)
        ids = relabel(bodies, self._semantic_ids) - 2  # relabel's -1 (unknown) -> -3, then structure
        ids = np.where(ids < FLOOR_ID, STRUCTURE_ID, ids)
        z = np.asarray(zbuf, dtype=np.float64).reshape(res, res)
        # OpenGL's depth buffer -> metres along the view axis
        depth = cam.far * cam.near / (cam.far - (cam.far - cam.near) * z)
        return ids.astype(np.int32), depth

    def _image(
        self, pose: Pose, turn_deg: int, res: int, segmentation: bool, everything: bool = False
    ) -> tuple:
        out = p.getCameraImage(
            res,
            res,
            self.view_matrix(pose, turn_deg),
            self._proj,
            renderer=p.ER_TINY_RENDERER,
            flags=0 if segmentation else p.ER_NO_SEGMENTATION_MASK,
            lightDirection=[0.4, 0.3, 1.0],
            lightAmbientCoeff=0.55,
            lightDiffuseCoeff=0.45,
            lightSpecularCoeff=0.05,
            shadow=0,
            physicsClientId=self._client,
        )
        return out if everything else (out[2], out[4])

    def close(self) -> None:
        if self._client >= 0 and p.isConnected(self._client):
            p.disconnect(self._client)
        self._client = -1
