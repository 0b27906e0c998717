"""Ray casting the world with open3d, and shading camera images from the hits.

The static street is one `RaycastingScene` built once per scene; the agents, posed at each timestamp,
go into a second, small scene, and every ray keeps the nearer of the two hits (rebuilding the static
scene per sweep would cost more than casting it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from ..open3d_import import import_open3d
from .meshes import Mesh
from .sky import SkyStyle, atmosphere, camera_response, sky_radiance

MISS = 4294967295  # open3d's primitive id for no hit


@dataclass
class Hits:
    t: np.ndarray  # (N,) distance along the unit ray, inf on a miss
    cls: np.ndarray  # (N,) uint8 class, 255 on a miss
    instance: np.ndarray  # (N,) int32, -1 static or miss
    normal: np.ndarray  # (N, 3) unit normal facing the ray
    albedo: np.ndarray  # (N, 3)

    @property
    def hit(self) -> np.ndarray:
        return np.isfinite(self.t)


def _scene(o3d, mesh: Mesh):
    scene = o3d.t.geometry.RaycastingScene()
    if mesh.num_triangles:
        scene.add_triangles(
            o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.triangles.astype(np.uint32))
        )
    return scene


def _face_normals(mesh: Mesh) -> np.ndarray:
    tri = mesh.vertices[mesh.triangles]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


class RayCaster:
    """Casts rays against a fixed static mesh plus, per call, a mesh of posed agents."""

    def __init__(self, static_mesh: Mesh, threads: int = 0) -> None:
        self._o3d = import_open3d()
        self.static = static_mesh
        self._static_scene = _scene(self._o3d, static_mesh)
        self._static_normals = _face_normals(static_mesh)
        self.threads = threads

    def _cast(self, scene, origins: np.ndarray, dirs: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        rays = self._o3d.core.Tensor(np.concatenate([origins, dirs], axis=1).astype(np.float32))
        ans = scene.cast_rays(rays, nthreads=self.threads)
        return ans["t_hit"].numpy().astype(np.float64), ans["primitive_ids"].numpy().astype(np.int64)

    def cast(self, origins: np.ndarray, dirs: np.ndarray, dynamic: Mesh) -> Hits:
        """(N, 3) origins and unit directions in the world frame -> nearest hits."""
        origins = np.broadcast_to(origins, dirs.shape)
        t_s, id_s = self._cast(self._static_scene, origins, dirs)
        n = len(dirs)
        t = t_s.copy()
        cls = np.full(n, 255, np.uint8)
        inst = np.full(n, -1, np.int32)
        normal = np.zeros((n, 3))
        albedo = np.zeros((n, 3))
        hs = id_s != MISS
        cls[hs] = self.static.tri_class[id_s[hs]]
        normal[hs] = self._static_normals[id_s[hs]]
        albedo[hs] = self.static.tri_albedo[id_s[hs]]
        if dynamic.num_triangles:
            t_d, id_d = self._cast(_scene(self._o3d, dynamic), origins, dirs)
            hd = (id_d != MISS) & (t_d < t)
            t[hd] = t_d[hd]
            cls[hd] = dynamic.tri_class[id_d[hd]]
            inst[hd] = dynamic.tri_instance[id_d[hd]]
            normal[hd] = _face_normals(dynamic)[id_d[hd]]
            albedo[hd] = dynamic.tri_albedo[id_d[hd]]
        flip = np.einsum("ij,ij->i", normal, dirs) > 0
        normal[flip] *= -1
        return Hits(t, cls, inst, normal, albedo)


# --- cameras -------------------------------------------------------------------------------------
_LIGHT = {  # ambient, sun, tint
    "day": (0.45, 0.75, (1.0, 1.0, 0.97)),
    "dusk": (0.25, 0.6, (1.0, 0.72, 0.5)),
    "night": (0.04, 0.0, (1.0, 0.9, 0.75)),  # the ambient of street lights
}


def _hash_noise(p: np.ndarray, scale: float) -> np.ndarray:
    """Deterministic value noise in [0, 1) from the integer cell of each point: a cheap texture."""
    cell = np.floor(p * scale)
    h = np.sin(cell @ np.array([12.9898, 78.233, 37.719])) * 43758.5453
    return h - np.floor(h)


def is_foliage(albedo: np.ndarray) -> np.ndarray:
    """(N, 3) albedos -> (N,) bool: green-dominated surfaces (canopies, bushes, grass, wooded hills)."""
    return (albedo[:, 1] > 1.3 * albedo[:, 0]) & (albedo[:, 1] > 1.3 * albedo[:, 2])


@dataclass(frozen=True)
class Camera:
    """A pinhole camera on the ego: its channel name, pose in the ego frame and intrinsics."""

    channel: str
    sensor_to_ego: np.ndarray  # (4, 4)
    intrinsic: np.ndarray  # (3, 3) at (width, height)
    width: int
    height: int


@dataclass
class CameraImage:
    rgb: np.ndarray  # (H, W, 3) uint8
    cls: np.ndarray  # (H, W) uint8, 255 where the ray hits nothing (sky)
    depth: np.ndarray  # (H, W) float32, z-depth in the camera frame, 0 for sky


def pixel_rays(cam: Camera) -> np.ndarray:
    """(H*W, 3) unit ray directions in the camera frame, through pixel centres, row-major."""
    u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    uv1 = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3)
    d = uv1 @ np.linalg.inv(cam.intrinsic).T
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def render_camera(
    caster: RayCaster,
    cam: Camera,
    cam_to_global: np.ndarray,
    rays_cam: np.ndarray,
    dynamic: Mesh,
    lighting: str,
    sun: np.ndarray,
    rng: np.random.Generator,
    sky: Optional[SkyStyle] = None,
) -> CameraImage:
    """One camera image: shaded surfaces (leaves with a coarse and a fine texture, everything else with
    a faint one), the scene's sky (`tacocc_prep.synth.sky`), haze with distance, the sun's glare, the
    exposure, sensor noise and the sensor's clipping."""
    sky = sky or SkyStyle("clear", 0.0, 1.0, 3000.0, 0.0, (0.0, 0.0, 0.0))
    R, o = cam_to_global[:3, :3], cam_to_global[:3, 3]
    dirs = rays_cam @ R.T
    hits = caster.cast(o[None, :], dirs, dynamic)
    hit = hits.hit
    pts = o + dirs * np.where(hit, hits.t, 0.0)[:, None]
    ambient, sun_k, tint = _LIGHT[lighting]
    leaves = is_foliage(hits.albedo)
    # leaves: clumps of light and shade at two scales (a canopy's texture survives downsampling)
    tex = np.where(
        leaves,
        0.45 + 0.7 * _hash_noise(pts, 3.0) + 0.45 * _hash_noise(pts, 11.0),
        0.82 + 0.22 * _hash_noise(pts, 2.0) + 0.08 * _hash_noise(pts, 9.0),
    )
    diffuse = np.clip(hits.normal @ sun, 0.0, 1.0)
    light = ambient + sun_k * diffuse
    if lighting == "night":  # the ego's headlights: ahead of it, falling off with distance
        forward = (cam_to_global @ np.linalg.inv(cam.sensor_to_ego))[:3, 0]
        ahead = np.clip(dirs @ forward, 0.0, 1.0) ** 2
        light = light + 0.8 * ahead / (1.0 + (np.where(hit, hits.t, 1e3) / 8.0) ** 2)
    colour = hits.albedo * tex[:, None] * light[:, None] * np.asarray(tint)
    colour[hit] = atmosphere(colour[hit], hits.t[hit], lighting, sky)
    colour[~hit] = sky_radiance(dirs[~hit], lighting, sky)
    colour = camera_response(colour, dirs, hit, sun, sky)
    sigma = 0.012 if lighting != "night" else 0.02
    colour = colour + rng.normal(0.0, sigma, colour.shape)
    srgb = np.clip(colour, 0.0, 1.0) ** (1 / 2.2)
    H, W = cam.height, cam.width
    rgb = (srgb * 255 + 0.5).astype(np.uint8).reshape(H, W, 3)
    depth = np.where(hit, hits.t * rays_cam[:, 2], 0.0).astype(np.float32).reshape(H, W)
    return CameraImage(rgb, hits.cls.reshape(H, W), depth)
