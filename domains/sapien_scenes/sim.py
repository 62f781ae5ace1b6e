"""SAPIEN 3 rendering of a scene spec: the only module that imports sapien.

Its own look, from the same spec numbers as the PyBullet houses: physically based materials
(roughness and metalness by kind of surface), procedural floor textures, a warm point light in
every room plus a cool sun and sky ambient, and Vulkan rasterisation (on a CPU, Mesa's lavapipe).
Actors are visual only; collisions stay on the spec's footprints, so they agree with the frame.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from domains.allocator import decay_on
from domains.geometry import Pose
from domains.semantic import FLOOR_ID, STRUCTURE_ID
from domains.sim import Camera, Frame, SimUnavailable, count_pixels, relabel
from domains.spec import House, ObjectSpec, Part

try:
    import sapien
except ImportError as e:  # pragma: no cover - sapien is a dependency; this names the fix
    raise SimUnavailable(f"SAPIEN is not installed ({e}); run `make test` or `pip install -e .`") from None

METALLIC = {"Television": 0.6, "Laptop": 0.7, "Fridge": 0.5, "FloorLamp": 0.4, "BaseballBat": 0.3}


def _quat(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> list[float]:
    """wxyz quaternion of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    return [
        cy * cp * cr + sy * sp * sr,
        cy * cp * sr - sy * sp * cr,
        cy * sp * cr + sy * cp * sr,
        sy * cp * cr - cy * sp * sr,
    ]


def _floor_texture(color: tuple[float, float, float], seed: int) -> np.ndarray:
    """Planks: bands of slightly varying tone with dark seams, as an RGBA uint8 image."""
    rng = np.random.default_rng(seed)
    img = np.ones((64, 64, 3)) * np.asarray(color)
    for k in range(8):
        img[k * 8 : (k + 1) * 8] *= rng.uniform(0.85, 1.1)
        img[k * 8] *= 0.6
    img *= 1 + 0.05 * rng.standard_normal((64, 64, 1))
    rgba = np.concatenate([np.clip(img, 0, 1), np.ones((64, 64, 1))], axis=2)
    return (rgba * 255).astype(np.uint8)


# SAPIEN tears its Vulkan device down when a process's last render system goes away and builds
# it again on the next one: 5-11 s each time here. One kept for the process's life makes opening
# an env after another (evaluation after training, one sweep trial after the next) take ~0.02 s.
_RENDER_SYSTEM: sapien.render.RenderSystem | None = None


class SapienSceneSim:
    """NavSim over SAPIEN 3's Vulkan renderer."""

    def __init__(self, camera: Camera) -> None:
        self.camera = camera
        self._scene: sapien.Scene | None = None
        self._cam: Any = None  # sapien's camera components, made in load()
        self._vis_cam: Any = None
        self._entity_to_object: dict[int, int] = {}
        self._semantic_ids: dict[
            int, int
        ] = {}  # entity id -> object id, FLOOR_ID for the floors' entity (`semantic`)
        decay_on()  # before SAPIEN allocates: under never-purge its memory grows without bound (domains.allocator)
        global _RENDER_SYSTEM
        try:
            if _RENDER_SYSTEM is None:
                # fails here, not mid-episode, when no device can render
                _RENDER_SYSTEM = sapien.render.RenderSystem()
        except RuntimeError as e:
            raise SimUnavailable(
                "SAPIEN found no Vulkan device that can render "
                f"({str(e).splitlines()[0] if str(e) else 'no detail'}); on a CPU install Mesa lavapipe 24.3+ "
                "(bash scripts/vulkan-deps.sh: mesa-vulkan-drivers and libvulkan1 from the backports suite), on a GPU its Vulkan driver"
            ) from None

    def _material(
        self, color: tuple[float, float, float], roughness: float, metallic: float = 0.0
    ) -> sapien.render.RenderMaterial:
        return sapien.render.RenderMaterial(base_color=[*color, 1.0], roughness=roughness, metallic=metallic)

    def _box(
        self,
        builder: sapien.ActorBuilder,
        center: list[float],
        half: list[float],
        mat: sapien.render.RenderMaterial,
    ) -> None:
        builder.add_box_visual(sapien.Pose(center), half_size=half, material=mat)

    def load(self, house: House) -> None:
        scene = sapien.Scene()
        self._entity_to_object = {}
        scene.set_ambient_light([0.32, 0.34, 0.4])
        scene.add_directional_light([0.3, 0.5, -1.0], [0.45, 0.47, 0.55])
        static = scene.create_actor_builder()
        # an entity of their own, so a semantic frame can tell floor from structure
        floors = scene.create_actor_builder()
        for room in house.rooms:
            cx, cy = (room.x0 + room.x1) / 2, (room.y0 + room.y1) / 2
            hx, hy = (room.x1 - room.x0) / 2, (room.y1 - room.y0) / 2
            floor = self._material(room.floor_color, 0.35)
            floor.base_color_texture = sapien.render.RenderTexture2D(
                _floor_texture(room.floor_color, house.seed + room.id), "R8G8B8A8Unorm"
            )
            self._box(floors, [cx, cy, -0.01], [hx, hy, 0.01], floor)
            self._box(
                static,
                [cx, cy, house.wall_height + 0.01],
                [hx, hy, 0.01],
                self._material((0.93, 0.92, 0.9), 0.9),
            )
            scene.add_point_light(
                [cx, cy, house.wall_height - 0.3],
                [1.6 * hx * hy / 4 + 1.0, 1.4 * hx * hy / 4 + 0.9, 1.0 * hx * hy / 4 + 0.7],
            )
        for w in house.walls:
            self._box(
                static,
                [(w.x0 + w.x1) / 2, (w.y0 + w.y1) / 2, w.height / 2],
                [(w.x1 - w.x0) / 2, (w.y1 - w.y0) / 2, w.height / 2],
                self._material(w.color, 0.85),
            )
        static.build_static(name="structure")
        floor_entity = floors.build_static(name="floors")
        for obj in house.objects:
            entity = self._build_object(scene, obj)
            self._entity_to_object[entity.per_scene_id] = obj.id
        self._semantic_ids = {**self._entity_to_object, floor_entity.per_scene_id: FLOOR_ID}
        res, vis, fov = (
            self.camera.resolution,
            self.camera.visibility_resolution,
            math.radians(self.camera.vfov_deg),
        )
        self._cam = scene.add_camera("agent", res, res, fov, self.camera.near, self.camera.far)
        self._vis_cam = scene.add_camera("visibility", vis, vis, fov, self.camera.near, self.camera.far)
        self._scene = scene

    def _build_object(self, scene: sapien.Scene, obj: ObjectSpec) -> sapien.Entity:
        builder = scene.create_actor_builder()
        yaw = math.radians(obj.yaw)
        c, s = math.cos(yaw), math.sin(yaw)
        metallic = METALLIC.get(obj.category, 0.0)
        for part in obj.parts:
            ox, oy, oz = part.offset
            pos = [obj.position[0] + c * ox - s * oy, obj.position[1] + s * ox + c * oy, obj.position[2] + oz]
            mat = self._material(part.color, 0.45 if metallic else 0.6, metallic)
            self._add_part(builder, part, pos, yaw, mat)
        return builder.build_static(name=f"{obj.category}-{obj.id}")

    @staticmethod
    def _add_part(
        builder: sapien.ActorBuilder,
        part: Part,
        pos: list[float],
        yaw: float,
        mat: sapien.render.RenderMaterial,
    ) -> None:
        sx, sy, sz = part.size
        if part.shape == "box":
            builder.add_box_visual(
                sapien.Pose(pos, _quat(yaw)), half_size=[sx / 2, sy / 2, sz / 2], material=mat
            )
        elif part.shape == "sphere":
            builder.add_sphere_visual(sapien.Pose(pos), radius=sx / 2, material=mat)
        else:  # SAPIEN's cylinders run along their local x axis
            length = {"x": sx, "y": sy, "z": sz}[part.axis]
            radius = {"x": sy, "y": sx, "z": sx}[part.axis] / 2
            q = {"x": _quat(yaw), "y": _quat(yaw + math.pi / 2), "z": _quat(yaw, -math.pi / 2)}[part.axis]
            builder.add_cylinder_visual(
                sapien.Pose(pos, q), radius=radius, half_length=length / 2, material=mat
            )

    def _shoot(self, cam: sapien.render.RenderCameraComponent, pose: Pose, turn_deg: int) -> None:
        assert self._scene is not None, "load() a scene first"
        # SAPIEN cameras look along +x with z up; a positive pitch about y looks down.
        yaw, pitch = math.radians(pose.heading * turn_deg), math.radians(pose.horizon)
        cam.entity.set_pose(sapien.Pose([pose.x, pose.y, self.camera.height], _quat(yaw, pitch)))
        self._scene.update_render()
        cam.take_picture()

    def render(self, pose: Pose, turn_deg: int) -> Frame:
        self._shoot(self._cam, pose, turn_deg)
        return Frame(
            rgb=(np.clip(self._cam.get_picture("Color")[:, :, :3], 0, 1) * 255 + 0.5).astype(np.uint8)
        )

    def raw_render(self, pose: Pose, turn_deg: int) -> None:
        """The renderer's own work of `render` (pose, render, read back), without the uint8 conversion: what benchmarks time."""
        self._shoot(self._cam, pose, turn_deg)
        self._cam.get_picture("Color")

    def visible(self, pose: Pose, turn_deg: int) -> dict[int, int]:
        return count_pixels(self.segment(pose, turn_deg))

    def segment(self, pose: Pose, turn_deg: int) -> np.ndarray:
        self._shoot(self._vis_cam, pose, turn_deg)
        entities = self._vis_cam.get_picture("Segmentation")[:, :, 1].astype(np.int64)
        return relabel(entities, self._entity_to_object)  # walls, floors: -1

    def semantic(self, pose: Pose, turn_deg: int) -> tuple[np.ndarray, np.ndarray]:
        """(R, R) object ids (FLOOR_ID on floors, STRUCTURE_ID elsewhere) and depth in metres along the view axis, at
        the frame's resolution, from one picture: what the semantic_oracle backbone reads, as PyBullet's sim gives it."""
        self._shoot(self._cam, pose, turn_deg)
        entities = self._cam.get_picture("Segmentation")[:, :, 1].astype(np.int64)
        ids = np.full(entities.shape, STRUCTURE_ID, dtype=np.int32)
        for entity, oid in self._semantic_ids.items():
            ids[entities == entity] = oid
        # SAPIEN's "Position" picture is camera-space xyz, OpenGL-style (the camera looks down -z).
        depth = -self._cam.get_picture("Position")[:, :, 2].astype(np.float64)
        return ids, depth

    def close(self) -> None:
        self._cam = self._vis_cam = None
        self._scene = None
