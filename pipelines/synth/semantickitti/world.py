"""The shared street world seen with SemanticKITTI classes: meshes and solids coded with raw label ids.

The world (world.py) carries nuScenes-Occupancy classes. For the SemanticKITTI layout every triangle and
every solid gets a SemanticKITTI *raw* id (tacocc/data/semantickitti.json ``raw_labels``), all below 256,
so the shared ray caster and renderer (which carry a uint8 class per triangle) return raw ids directly.

The table (nuScenes-Occupancy class -> raw id -> the SSC class it trains as):

    car                  -> 10 car                    barrier           -> 51 fence
    bus                  -> 13 bus -> other-vehicle   driveable_surface -> 40 road
    truck                -> 18 truck                  other_flat        -> 44 parking
    trailer              -> 20 other-vehicle          sidewalk          -> 48 sidewalk
    construction_vehicle -> 20 other-vehicle          terrain           -> 72 terrain
    bicycle              -> 11 bicycle   (moving: 31 bicyclist)         manmade    -> 50 building
    motorcycle           -> 15 motorcycle (moving: 32 motorcyclist)     vegetation -> 70 vegetation
    pedestrian           -> 30 person
    traffic_cone         -> 99 other-object (SSC ignore, 255)

plus world parts that nuScenes merges into a stuff class: tree trunks (vegetation boxes) -> 71 trunk,
poles (thin manmade boxes) -> 80 pole. The world has no signs, so this layout adds a thin sign panel
(-> 81 traffic-sign) to every other pole; it is added here, never in world.py, so the nuScenes layout's
bytes do not change. The world's cycles are all parked (no riders), so 31 / 32 stay unused today.
Empty space is raw 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List

import numpy as np

from tacocc.classes import CLASS_INDEX as C
from tacocc.classes import CLASS_NAMES

from .. import meshes as M
from ..meshes import Mesh
from ..world import SIDEWALK_HEIGHT, Agent, Solid, World

UNLABELED = 0
NUSCENES_TO_RAW: Dict[str, int] = {
    "car": 10,
    "bus": 13,
    "truck": 18,
    "trailer": 20,
    "construction_vehicle": 20,
    "bicycle": 11,
    "motorcycle": 15,
    "pedestrian": 30,
    "traffic_cone": 99,
    "barrier": 51,
    "driveable_surface": 40,
    "other_flat": 44,
    "sidewalk": 48,
    "terrain": 72,
    "manmade": 50,
    "vegetation": 70,
}
MOVING_RAW: Dict[str, int] = {"bicycle": 31, "motorcycle": 32}  # a moving cycle carries its rider
TRUNK, POLE, TRAFFIC_SIGN = 71, 80, 81
# (N_nuscenes_classes,) lookup nuScenes class index -> raw id (empty -> 0)
_RAW_OF_CLASS = np.zeros(256, np.uint8)
for _name, _raw in NUSCENES_TO_RAW.items():
    _RAW_OF_CLASS[C[_name]] = _raw

POLE_WIDTH = 0.22  # world.py's pole cross-section
SIGN_SIZE = (0.04, 0.7, 0.7)  # a sign panel: thin along the street, facing the traffic
SIGN_CENTRE_HEIGHT = 2.6  # above the sidewalk


@dataclass
class KittiWorld:
    """The world with raw SemanticKITTI ids in place of nuScenes classes (meshes and solids)."""

    world: World
    static_mesh: Mesh  # the world's static mesh (+ sign panels), tri_class = raw id
    solids: List[Solid]  # static solids (+ sign panels), cls = raw id
    agent_meshes: List[Mesh]  # per agent, in its box frame, tri_class = raw id
    agent_raw: List[int]
    backdrop: Mesh  # the world's hills, tri_class = raw id (seen by the sensors, never labelled)

    def dynamic(self, t: float) -> Mesh:
        """All agents posed at time t, as one mesh (raw ids)."""
        return M.merge(m.transformed(a.pose(t)) for a, m in zip(self.world.agents, self.agent_meshes))

    def agent_solids(self, t: float) -> List[Solid]:
        """Every agent's box parts posed at time t (world frame, raw ids)."""
        out = []
        for a, raw in zip(self.world.agents, self.agent_raw):
            T = a.pose(t)
            for p in a.parts:
                out.append(Solid(p.kind, T[:3, :3] @ p.center + T[:3, 3], p.size, a.yaw + p.yaw, raw, p.group))
        return out


def agent_raw_id(agent: Agent) -> int:
    name = CLASS_NAMES[agent.cls]
    if agent.speed > 0 and name in MOVING_RAW:
        return MOVING_RAW[name]
    return NUSCENES_TO_RAW[name]


def _recoded(mesh: Mesh, raw: np.ndarray) -> Mesh:
    return Mesh(mesh.vertices, mesh.triangles, raw.astype(np.uint8), mesh.tri_albedo, mesh.tri_instance)


def _is_pole(s: Solid) -> bool:
    return s.kind == "box" and s.cls == C["manmade"] and s.group == "object" and np.allclose(s.size[:2], POLE_WIDTH)


def _is_trunk(s: Solid) -> bool:
    return s.kind == "box" and s.cls == C["vegetation"]


def _triangles_in_box(mesh: Mesh, s: Solid, eps: float = 1e-3) -> np.ndarray:
    """(T,) bool: triangles whose three vertices lie in the (yaw-free) box of ``s``, grown by ``eps``.
    World poles and trunks are axis-aligned boxes, so all their faces and nothing else pass."""
    tri = mesh.vertices[mesh.triangles]  # (T, 3, 3)
    half = np.asarray(s.size) / 2 + eps
    return np.all(np.abs(tri - s.center) <= half, axis=(1, 2))


def _sign_panels(world: World, poles: List[Solid]) -> List[Solid]:
    """A panel in front of every other pole (in the order world.py placed them), facing the traffic
    of its side of the street: right-side signs face the ego (-x), left-side ones the oncoming lanes."""
    out = []
    for i, p in enumerate(poles):
        if i % 2:
            continue
        side = 1.0 if p.center[1] > 0 else -1.0
        x = p.center[0] + side * (POLE_WIDTH / 2 + SIGN_SIZE[0] / 2 + 0.01)
        centre = np.array([x, p.center[1], SIDEWALK_HEIGHT + SIGN_CENTRE_HEIGHT])
        out.append(Solid("box", centre, np.asarray(SIGN_SIZE, float), 0.0, TRAFFIC_SIGN, "object"))
    return out


def kitti_world(world: World) -> KittiWorld:
    """Recode a built world with raw SemanticKITTI ids (deterministic: consumes no random numbers)."""
    static = world.static_mesh
    raw = _RAW_OF_CLASS[static.tri_class].copy()
    solids: List[Solid] = []
    poles = [s for s in world.solids if _is_pole(s)]
    for s in world.solids:
        code = int(_RAW_OF_CLASS[s.cls])
        if _is_pole(s) or _is_trunk(s):
            code = POLE if _is_pole(s) else TRUNK
            raw[_triangles_in_box(static, s) & (static.tri_class == s.cls)] = code
        solids.append(Solid(s.kind, s.center, s.size, s.yaw, code, s.group))
    signs = _sign_panels(world, poles)
    sign_meshes = [M.box(s.center, s.size, 0.0, TRAFFIC_SIGN, (0.85, 0.15, 0.12)) for s in signs]
    static_mesh = M.merge([_recoded(static, raw)] + sign_meshes)
    agent_meshes, agent_raw = [], []
    for a in world.agents:
        code = agent_raw_id(a)
        agent_meshes.append(_recoded(a.mesh, np.full(a.mesh.num_triangles, code)))
        agent_raw.append(code)
    backdrop = _recoded(world.backdrop, _RAW_OF_CLASS[world.backdrop.tri_class])
    return KittiWorld(world, static_mesh, solids + signs, agent_meshes, agent_raw, backdrop)
