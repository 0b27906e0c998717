"""Densifying an aggregated point cloud by surface reconstruction (SurroundOcc's recipe, on CPU libraries).

- normals from the ``k`` nearest neighbours (open3d), turned to face the sensor that saw each point
  (SurroundOcc turns them towards the keyframe's sensor; one scene-wide cloud has many sensor positions);
- open3d's screened Poisson reconstruction, and the vertices whose density lies in the lowest
  ``min_density`` quantile removed: Poisson closes the surface everywhere, and the closure it invents
  far from any point has low density;
- the mesh as points no farther apart than ``spacing`` (trimesh's ``subdivide_to_size``: every edge
  longer than that is split), so that voxelizing its vertices leaves no gap in a surface.

open3d's Poisson solver gives the same mesh for the same input only on one thread (measured: on two,
the vertices differ from run to run in their last bits), so it runs on one and a rerun writes the same
bytes; the scenes run in parallel instead.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np

from ..open3d_import import import_open3d


def oriented_normals(points: np.ndarray, viewpoints: np.ndarray, neighbors: int) -> np.ndarray:
    """(N, 3) unit normals by PCA over ``neighbors`` nearest points, each flipped to face its
    viewpoint (N, 3) (the sensor position the point was seen from)."""
    o3d = import_open3d()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, np.float64)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(int(neighbors)))
    normals = np.asarray(pcd.normals)
    flip = np.einsum("ij,ij->i", normals, viewpoints - points) < 0
    normals[flip] *= -1
    return normals


def poisson_mesh(
    points: np.ndarray, normals: np.ndarray, depth: int, min_density: float
) -> Tuple[np.ndarray, np.ndarray]:
    """Screened Poisson surface of oriented points -> (vertices (V, 3), triangles (T, 3) int64), with
    the vertices in the lowest ``min_density`` quantile of density (and their triangles) removed."""
    o3d = import_open3d()
    if len(points) < 4:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, np.float64)))
    pcd.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, np.float64))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=int(depth), n_threads=1)
    density = np.asarray(density)
    if min_density > 0 and len(density):
        mesh.remove_vertices_by_mask(density < np.quantile(density, min_density))
    return np.asarray(mesh.vertices).copy(), np.asarray(mesh.triangles).astype(np.int64)


def surface_points(vertices: np.ndarray, triangles: np.ndarray, spacing: float) -> np.ndarray:
    """The mesh's vertices after splitting every edge longer than ``spacing`` (trimesh), (P, 3)."""
    if not len(triangles):
        return np.asarray(vertices, np.float64).reshape(-1, 3)
    from trimesh.remesh import subdivide_to_size

    v, _ = subdivide_to_size(np.asarray(vertices, np.float64), np.asarray(triangles, np.int64), max_edge=float(spacing))
    return np.asarray(v, np.float64)
