"""Triangle meshes with a class id and an albedo per triangle, and the few primitives a street needs.

A `Mesh` is plain arrays: vertices (V, 3) float64, triangles (T, 3) int64, and per triangle a class
index (T,) uint8, an RGB albedo (T, 3) float32 in 0..1 and an instance id (T,) int32 (-1 for static
stuff). Meshes are merged into one per ray-casting scene, because open3d's `cast_rays` returns
primitive ids local to each added geometry.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence, Tuple

import numpy as np


@dataclass
class Mesh:
    vertices: np.ndarray  # (V, 3) float64
    triangles: np.ndarray  # (T, 3) int64
    tri_class: np.ndarray  # (T,) uint8
    tri_albedo: np.ndarray  # (T, 3) float32, linear RGB in 0..1
    tri_instance: np.ndarray  # (T,) int32, -1 = static

    @property
    def num_triangles(self) -> int:
        return int(self.triangles.shape[0])

    def transformed(self, T: np.ndarray) -> "Mesh":
        """This mesh with vertices mapped by a (4, 4) transform."""
        v = self.vertices @ T[:3, :3].T + T[:3, 3]
        return Mesh(v, self.triangles, self.tri_class, self.tri_albedo, self.tri_instance)


def empty_mesh() -> Mesh:
    return Mesh(
        np.zeros((0, 3)),
        np.zeros((0, 3), np.int64),
        np.zeros(0, np.uint8),
        np.zeros((0, 3), np.float32),
        np.zeros(0, np.int32),
    )


def merge(meshes: Iterable[Mesh]) -> Mesh:
    meshes = [m for m in meshes if m.num_triangles]
    if not meshes:
        return empty_mesh()
    offsets = np.cumsum([0] + [m.vertices.shape[0] for m in meshes[:-1]])
    return Mesh(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.triangles + o for m, o in zip(meshes, offsets)]),
        np.concatenate([m.tri_class for m in meshes]),
        np.concatenate([m.tri_albedo for m in meshes]),
        np.concatenate([m.tri_instance for m in meshes]),
    )


def _finish(vertices: np.ndarray, triangles: np.ndarray, cls: int, albedo: Sequence[float], instance: int) -> Mesh:
    t = len(triangles)
    return Mesh(
        np.asarray(vertices, dtype=np.float64),
        np.asarray(triangles, dtype=np.int64),
        np.full(t, cls, np.uint8),
        np.tile(np.asarray(albedo, np.float32), (t, 1)),
        np.full(t, instance, np.int32),
    )


# Outward-facing winding (counter-clockwise seen from outside) for the 8 corners of a unit box.
_BOX_CORNERS = (
    np.array(
        [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]],
        dtype=np.float64,
    )
    * 0.5
)
_BOX_FACES = np.array(
    [
        [0, 2, 1],
        [0, 3, 2],  # bottom
        [4, 5, 6],
        [4, 6, 7],  # top
        [0, 1, 5],
        [0, 5, 4],  # -y
        [2, 3, 7],
        [2, 7, 6],  # +y
        [1, 2, 6],
        [1, 6, 5],  # +x
        [3, 0, 4],
        [3, 4, 7],  # -x
    ]
)


def box(
    center: Sequence[float],
    size: Sequence[float],
    yaw: float,
    cls: int,
    albedo: Sequence[float],
    instance: int = -1,
    bottom: bool = True,
) -> Mesh:
    """An oriented box: ``size`` = (length along heading x, width along y, height), yawed about z."""
    v = _BOX_CORNERS * np.asarray(size, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    faces = _BOX_FACES if bottom else _BOX_FACES[2:]
    return _finish(v @ R.T + np.asarray(center, dtype=np.float64), faces, cls, albedo, instance)


def quad(corners: np.ndarray, cls: int, albedo: Sequence[float], instance: int = -1) -> Mesh:
    """A planar quad from 4 corners in order (two triangles); faces +normal by the right-hand rule."""
    return _finish(np.asarray(corners, dtype=np.float64), np.array([[0, 1, 2], [0, 2, 3]]), cls, albedo, instance)


def rect_xy(x0: float, x1: float, y0: float, y1: float, z: float, cls: int, albedo: Sequence[float]) -> Mesh:
    """An upward-facing horizontal rectangle."""
    return quad(np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]]), cls, albedo)


def heightfield(xs: np.ndarray, ys: np.ndarray, zs: np.ndarray, cls: int, albedo: Sequence[float]) -> Mesh:
    """A terrain surface over the grid ``xs`` (nx,) x ``ys`` (ny,) with heights ``zs`` (ny, nx)."""
    X, Y = np.meshgrid(np.asarray(xs, float), np.asarray(ys, float))
    v = np.stack([X.ravel(), Y.ravel(), np.asarray(zs, float).ravel()], axis=1)
    nx = len(xs)
    i, j = np.meshgrid(np.arange(len(ys) - 1), np.arange(nx - 1), indexing="ij")
    a = (i * nx + j).ravel()
    tris = np.concatenate([np.stack([a, a + 1, a + nx + 1], 1), np.stack([a, a + nx + 1, a + nx], 1)])
    return _finish(v, tris, cls, albedo, -1)


def cone(
    center_base: Sequence[float],
    radius: float,
    height: float,
    cls: int,
    albedo: Sequence[float],
    instance: int = -1,
    sides: int = 8,
) -> Mesh:
    """A cone (pyramid with ``sides`` faces) standing on its base."""
    a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    base = np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros(sides)], 1)
    v = np.concatenate([base, [[0, 0, height]], [[0, 0, 0]]]) + np.asarray(center_base, dtype=np.float64)
    apex, bc = sides, sides + 1
    tris = [[i, (i + 1) % sides, apex] for i in range(sides)] + [[(i + 1) % sides, i, bc] for i in range(sides)]
    return _finish(v, np.array(tris), cls, albedo, instance)


def _icosahedron() -> Tuple[np.ndarray, np.ndarray]:
    p = (1 + 5**0.5) / 2
    v = np.array(
        [
            [-1, p, 0],
            [1, p, 0],
            [-1, -p, 0],
            [1, -p, 0],
            [0, -1, p],
            [0, 1, p],
            [0, -1, -p],
            [0, 1, -p],
            [p, 0, -1],
            [p, 0, 1],
            [-p, 0, -1],
            [-p, 0, 1],
        ],
        dtype=np.float64,
    )
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    f = np.array(
        [
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ]
    )
    return v, f


def ellipsoid(
    center: Sequence[float], radii: Sequence[float], cls: int, albedo: Sequence[float], instance: int = -1
) -> Mesh:
    """An icosahedron scaled to the given radii (a tree crown, a bush)."""
    v, f = _icosahedron()
    return _finish(v * np.asarray(radii) + np.asarray(center, dtype=np.float64), f, cls, albedo, instance)


def sample_surface(mesh: Mesh, spacing: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points on every triangle at most about ``spacing`` apart -> (points (P, 3), class (P,), instance (P,)).

    Each triangle is sampled on a lattice spanned by its two edges that meet at the vertex opposite its
    longest edge: the count grows with the area, never with the length of one long edge alone, so long
    thin faces (kerbs) stay cheap. Fully vectorised over triangles.
    """
    if mesh.num_triangles == 0:
        return np.zeros((0, 3)), np.zeros(0, np.uint8), np.zeros(0, np.int32)
    tri = mesh.vertices[mesh.triangles]  # (T, 3 vertices, 3)
    edge_len = np.linalg.norm(tri[:, [1, 2, 0]] - tri[:, [2, 0, 1]], axis=2)  # edge opposite vertex i
    apex = np.argmax(edge_len, axis=1)
    order = (apex[:, None] + np.arange(3)[None, :]) % 3
    tri = np.take_along_axis(tri, order[:, :, None], axis=1)
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    n1 = np.maximum(1, np.ceil(np.linalg.norm(e1, axis=1) / spacing)).astype(np.int64)
    n2 = np.maximum(1, np.ceil(np.linalg.norm(e2, axis=1) / spacing)).astype(np.int64)
    counts = (n1 + 1) * (n2 + 1)
    tri_idx = np.repeat(np.arange(len(counts)), counts)
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    i = local // (n2[tri_idx] + 1)
    j = local % (n2[tri_idx] + 1)
    a = i / n1[tri_idx]
    b = j / n2[tri_idx]
    keep = a + b <= 1.0 + 1e-9
    tri_idx, a, b = tri_idx[keep], a[keep], b[keep]
    pts = v0[tri_idx] + a[:, None] * e1[tri_idx] + b[:, None] * e2[tri_idx]
    return pts, mesh.tri_class[tri_idx], mesh.tri_instance[tri_idx]
