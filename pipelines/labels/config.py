"""`LabelConfig`: everything that decides the bytes of `tacocc-prep labels`' output.

The defaults follow SurroundOcc's script (``tools/generate_occupancy_nuscenes``: boxes grown by 1.1 and
lowered by 0.1 m, normals from 20 neighbours, Poisson reconstruction with the vertices of the lowest 10 %
density removed, the 200 x 200 x 16 grid at 0.5 m in the keyframe's lidar frame) where this pipeline does
the same step; `docs/labels.md` says where it differs and why.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Optional

from tacocc.grid import GridSpec, nuscenes_occ_grid


@dataclass(frozen=True)
class LabelConfig:
    sweeps: Optional[int] = None  # sweeps used between consecutive keyframes (None: all; 0: keyframes only)
    box_scale: float = 1.1  # SurroundOcc grows each box by 10 % to catch its object's points ...
    box_drop: float = 0.1  # ... and lowers its bottom by 0.1 m
    min_range: float = 1.0  # metres from the sensor: closer returns are dropped (the devkit's remove_close)
    ego_margin: float = 0.1  # the ego body box (tacocc_prep.lidar) grown by this; its returns are dropped
    noise_cell: float = 0.2  # static points: a cell of this size ...
    noise_min_frames: int = (
        2  # ... must hold returns of at least this many lidar files (spurious returns do not repeat)
    )
    cell: float = 0.2  # the static cloud is thinned to one point per cell of this size before meshing
    object_cell: float = 0.05  # and each object's cloud (in its box frame)
    mesh: bool = True  # densify by surface reconstruction (False: the aggregated points voxelized as they are)
    poisson_depth: int = 9  # octree depth per tile: a 140 m tile (with its overlap) in cells of 0.3 m
    poisson_tile: float = 120.0  # the static cloud is reconstructed in square tiles of this side ...
    poisson_overlap: float = 10.0  # ... each with this much of its neighbours' points around it
    mesh_reach: Optional[float] = 0.6  # drop mesh points farther than this from every input point
    min_density: float = 0.1  # remove the mesh vertices whose Poisson density is in this lowest quantile
    normal_neighbors: int = 20  # points per normal estimate
    surface_spacing: float = 0.25  # the mesh is sampled at most this far apart before voxelization
    ground_fill: bool = True  # complete the unseen ground as a height field (pipelines/labels/ground.py)
    ground_cell: float = 0.5  # its bird's-eye-view cells
    ground_radius: float = 60.0  # metres from observed ground that the fill reaches
    below_ground: Optional[float] = 0.1  # mesh points this far below the lowest ground seen in their cell are dropped
    mirror_objects: bool = True  # add each object's points mirrored across its length axis (the side not seen)
    visibility: bool = False  # also write the lidar and camera visibility masks
    grid: GridSpec = field(default_factory=nuscenes_occ_grid)

    def __post_init__(self) -> None:
        checks = [
            (self.sweeps is None or self.sweeps >= 0, f"sweeps must be >= 0, got {self.sweeps}"),
            (self.box_scale > 0, f"box_scale must be > 0, got {self.box_scale}"),
            (self.box_drop >= 0, f"box_drop must be >= 0, got {self.box_drop}"),
            (self.min_range >= 0 and self.ego_margin >= 0, "min_range and ego_margin must be >= 0"),
            (self.noise_cell > 0 and self.noise_min_frames >= 1, "noise_cell must be > 0 and noise_min_frames >= 1"),
            (self.cell > 0 and self.object_cell > 0 and self.surface_spacing > 0, "cell sizes must be > 0"),
            (self.poisson_tile > 0 and self.poisson_overlap >= 0, "poisson_tile must be > 0 and poisson_overlap >= 0"),
            (5 <= self.poisson_depth <= 13, f"poisson_depth must be 5..13, got {self.poisson_depth}"),
            (0 <= self.min_density < 1, f"min_density must be in [0, 1), got {self.min_density}"),
            (self.normal_neighbors >= 3, f"normal_neighbors must be >= 3, got {self.normal_neighbors}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"LabelConfig: {message}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["grid"] = {"pc_range": list(self.grid.pc_range), "voxel_size": list(self.grid.voxel_size)}
        return d


def surroundocc() -> LabelConfig:
    """The default: SurroundOcc's recipe (`LabelConfig`'s defaults)."""
    return LabelConfig()
