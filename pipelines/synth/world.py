"""A procedural street: static stuff as one triangle mesh, agents as posed meshes, and the ego's path.

Global frame: x along the street, y across it (left of the ego's driving direction), z up, ground at
z = 0. The ego drives along +x in a right-hand lane. Cross-section from the centre out, on both sides:
road (lanes, optional parking lane) | kerb + sidewalk (z = 0.15) | a strip of alternating terrain and
other_flat (parking, plazas) | a building zone (terrain with buildings, trees, bushes). Every class
appears in every scene; a scene's flavour ("large" or "small") shifts the counts between vehicles and
people / bicycles / cones / barriers, which is what the k-frequency evaluation splits on.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Tuple

import numpy as np

from tacocc.classes import CLASS_INDEX as C

from . import meshes as M
from .config import SynthConfig
from .meshes import Mesh
from .sky import SkyStyle, draw_sky_style

LANE_WIDTH = 3.5
SIDEWALK_HEIGHT = 0.15
WORLD_HALF_WIDTH = 62.0
KEYFRAME_INTERVAL = 0.5  # seconds (2 Hz)
SWEEP_INTERVAL = 0.05  # seconds (20 Hz)
NOISE_BY_WEATHER = {"clear": 0.002, "rain": 0.008, "dust": 0.015}


@dataclass
class Solid:
    """A shape whose interior the labels may fill: an oriented box or an axis-aligned ellipsoid."""

    kind: str  # "box" or "ellipsoid"
    center: np.ndarray  # (3,)
    size: np.ndarray  # box: (length, width, height); ellipsoid: radii
    yaw: float
    cls: int
    group: str  # "building" (filled only with --fill all) or "object"


@dataclass
class Agent:
    instance_id: str
    cls: int
    category: str
    size_lwh: np.ndarray  # (3,) length, width, height
    start: np.ndarray  # (3,) box centre at t = 0
    yaw: float
    speed: float  # m/s along the heading
    mesh: Mesh  # in the box frame (x forward, centred)
    parts: List[Solid]  # box-frame solids for the label fill
    attribute: str

    def center(self, t: float) -> np.ndarray:
        return self.start + self.speed * t * np.array([np.cos(self.yaw), np.sin(self.yaw), 0.0])

    def pose(self, t: float) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        T = np.eye(4)
        T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        T[:3, 3] = self.center(t)
        return T

    @property
    def velocity(self) -> np.ndarray:
        return self.speed * np.array([np.cos(self.yaw), np.sin(self.yaw), 0.0])


@dataclass
class EgoPath:
    lane_y: float
    speed: float
    sway: float
    sway_period: float

    def position(self, t: float) -> np.ndarray:
        return np.array([self.speed * t, self.lane_y + self.sway * np.sin(2 * np.pi * t / self.sway_period), 0.0])

    def yaw(self, t: float) -> float:
        dy = self.sway * 2 * np.pi / self.sway_period * np.cos(2 * np.pi * t / self.sway_period)
        return float(np.arctan2(dy, self.speed))

    def pose(self, t: float) -> np.ndarray:
        """Ego -> global at time t."""
        y = self.yaw(t)
        c, s = np.cos(y), np.sin(y)
        T = np.eye(4)
        T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        T[:3, 3] = self.position(t)
        return T


@dataclass
class World:
    static_mesh: Mesh
    solids: List[Solid]
    agents: List[Agent]
    ego: EgoPath
    lighting: str
    weather: str
    noise_rate: float
    flavour: str
    sun_direction: np.ndarray
    x_range: Tuple[float, float]
    road_half: float = 0.0
    notes: dict = field(default_factory=dict)
    sky: SkyStyle = field(default_factory=lambda: SkyStyle("clear", 0.0, 1.0, 3000.0, 0.0, (0.0, 0.0, 0.0)))
    backdrop: Mesh = field(default_factory=M.empty_mesh)  # hills beyond the street: seen, never labelled


# --- agents -------------------------------------------------------------------------------------
# Typical (length, width, height) in metres.
_AGENT_SIZES = {
    "car": (4.5, 1.9, 1.6),
    "truck": (7.0, 2.5, 3.2),
    "bus": (11.5, 2.9, 3.4),
    "trailer": (9.0, 2.6, 3.6),
    "construction_vehicle": (6.5, 2.8, 3.2),
    "motorcycle": (2.1, 0.8, 1.4),
    "bicycle": (1.8, 0.6, 1.2),
    "pedestrian": (0.7, 0.7, 1.75),
    "traffic_cone": (0.4, 0.4, 0.75),
    "barrier": (0.5, 2.2, 1.0),
}
_CATEGORY = {
    "car": "vehicle.car",
    "truck": "vehicle.truck",
    "bus": "vehicle.bus.rigid",
    "trailer": "vehicle.trailer",
    "construction_vehicle": "vehicle.construction",
    "motorcycle": "vehicle.motorcycle",
    "bicycle": "vehicle.bicycle",
    "pedestrian": "human.pedestrian.adult",
    "traffic_cone": "movable_object.trafficcone",
    "barrier": "movable_object.barrier",
}


def _part(center, size) -> Tuple[np.ndarray, np.ndarray]:
    return np.asarray(center, float), np.asarray(size, float)


def _agent_parts(name: str, l: float, w: float, h: float) -> List[Tuple[np.ndarray, np.ndarray, float]]:
    """Box parts in the agent's frame (centre, size, albedo scale): a recognisable silhouette."""
    z0 = -h / 2
    if name == "car":
        return [
            (*_part((0, 0, z0 + 0.1 + 0.25 * h), (l, w, 0.5 * h)), 1.0),
            (*_part((-0.1 * l, 0, z0 + 0.1 + 0.71 * h), (0.55 * l, 0.92 * w, 0.42 * h)), 0.35),
        ]
    if name == "truck":
        return [
            (*_part((0.37 * l, 0, 0), (0.26 * l, w, 0.85 * h)), 1.0),
            (*_part((-0.13 * l, 0, 0.05 * h), (0.72 * l, w, 0.9 * h)), 0.8),
        ]
    if name == "bus":
        return [(*_part((0, 0, 0.03 * h), (l, w, 0.94 * h)), 1.0)]
    if name == "trailer":
        return [
            (*_part((0, 0, 0.1 * h), (l, w, 0.8 * h)), 1.0),
            (*_part((0, 0, -0.4 * h), (0.3 * l, 0.8 * w, 0.2 * h)), 0.3),
        ]
    if name == "construction_vehicle":
        return [
            (*_part((0, 0, -0.2 * h), (l, w, 0.6 * h)), 1.0),
            (*_part((-0.2 * l, 0, 0.3 * h), (0.35 * l, 0.7 * w, 0.4 * h)), 0.6),
            (*_part((0.3 * l, 0, 0.15 * h), (0.5 * l, 0.2 * w, 0.15 * h)), 0.8),
        ]
    if name in ("motorcycle", "bicycle"):
        return [
            (*_part((0, 0, -0.1 * h), (l, 0.35 * w, 0.6 * h)), 1.0),
            (*_part((0.35 * l, 0, 0.3 * h), (0.12 * l, w, 0.15 * h)), 0.5),
        ]
    if name == "pedestrian":
        return [
            (*_part((0, 0, z0 + 0.24 * h), (0.5 * l, 0.6 * w, 0.48 * h)), 0.5),
            (*_part((0, 0, z0 + 0.64 * h), (0.6 * l, w, 0.32 * h)), 1.0),
            (*_part((0, 0, z0 + 0.9 * h), (0.4 * l, 0.4 * w, 0.2 * h)), 0.8),
        ]
    if name == "barrier":
        return [(*_part((0, 0, 0), (l, w, h)), 1.0)]
    raise ValueError(name)


def make_agent(
    name: str,
    instance_id: str,
    center_xy: Tuple[float, float],
    yaw: float,
    speed: float,
    rng: np.random.Generator,
    ground_z: float = 0.0,
    attribute: str = "",
) -> Agent:
    l, w, h = np.asarray(_AGENT_SIZES[name]) * rng.uniform(0.9, 1.1, 3)
    cls = C[name]
    if name == "car":
        colour = rng.choice(
            [(0.8, 0.1, 0.1), (0.1, 0.2, 0.6), (0.85, 0.85, 0.85), (0.1, 0.1, 0.1), (0.5, 0.5, 0.55), (0.2, 0.45, 0.3)]
        )
    elif name == "bus":
        colour = rng.choice([(0.9, 0.75, 0.1), (0.85, 0.2, 0.15), (0.9, 0.9, 0.9)])
    elif name == "construction_vehicle":
        colour = (0.95, 0.65, 0.05)
    elif name == "pedestrian":
        colour = rng.uniform(0.1, 0.8, 3)
    else:
        colour = rng.uniform(0.2, 0.9, 3)
    colour = np.asarray(colour, float)
    parts, meshes = [], []
    if name == "traffic_cone":
        meshes.append(M.cone((0, 0, -h / 2), w / 2, h, cls, (0.95, 0.35, 0.05)))
        parts.append(Solid("box", np.array([0, 0, -h / 4]), np.array([0.6 * w, 0.6 * w, h / 2]), 0.0, cls, "object"))
    else:
        for centre, size, shade in _agent_parts(name, l, w, h):
            meshes.append(M.box(centre, size, 0.0, cls, np.clip(colour * shade, 0, 1)))
            parts.append(Solid("box", centre, size, 0.0, cls, "object"))
    mesh = M.merge(meshes)
    mesh.tri_instance[:] = int(instance_id.split("-")[-1])
    if not attribute:
        attribute = _default_attribute(name, speed)
    start = np.array([center_xy[0], center_xy[1], ground_z + h / 2])
    return Agent(instance_id, cls, _CATEGORY[name], np.array([l, w, h]), start, yaw, speed, mesh, parts, attribute)


def _default_attribute(name: str, speed: float) -> str:
    if name in ("car", "truck", "bus", "trailer", "construction_vehicle"):
        return "vehicle.moving" if speed > 0 else "vehicle.parked"
    if name in ("motorcycle", "bicycle"):
        return "cycle.with_rider" if speed > 0 else "cycle.without_rider"
    if name == "pedestrian":
        return "pedestrian.moving" if speed > 0 else "pedestrian.standing"
    return ""


# --- the street ---------------------------------------------------------------------------------
class _Placer:
    """Rejection sampling of footprints (as circles) so that nothing overlaps."""

    def __init__(self) -> None:
        self.circles: List[Tuple[float, float, float]] = []

    def free(self, x: float, y: float, r: float) -> bool:
        return all((x - cx) ** 2 + (y - cy) ** 2 > (r + cr) ** 2 for cx, cy, cr in self.circles)

    def add(self, x: float, y: float, r: float) -> None:
        self.circles.append((x, y, r))


def build_world(cfg: SynthConfig, scene_index: int, rng: np.random.Generator) -> World:
    flavour = cfg.scene_flavour(scene_index)
    lighting = cfg.scene_lighting(scene_index)
    # details the street's layout does not depend on (tall and lumpy crowns, hills) come from their own
    # stream, so the layout and its agents stay what the same seed always gave
    detail = np.random.default_rng([cfg.seed, scene_index, 1])
    weather = str(rng.choice(list(NOISE_BY_WEATHER)))
    noise_rate = cfg.noise_rate if cfg.noise_rate >= 0 else NOISE_BY_WEATHER[weather]
    duration = (cfg.frames - 1) * KEYFRAME_INTERVAL + cfg.sweeps * SWEEP_INTERVAL
    lanes = int(rng.integers(1, 3))  # per direction
    parking_lane = bool(rng.random() < 0.6)
    lane_half = lanes * LANE_WIDTH
    road_half = lane_half + (2.5 if parking_lane else 0.0)
    ego = EgoPath(
        lane_y=-LANE_WIDTH / 2,
        speed=float(rng.uniform(4.0, 7.0)),
        sway=float(rng.uniform(0.0, 0.35)),
        sway_period=float(rng.uniform(6, 12)),
    )
    x0, x1 = -75.0, ego.speed * duration + 75.0
    sw = float(rng.uniform(2.5, 4.0))
    strip = float(rng.uniform(7.0, 13.0))
    zone = road_half + sw + strip  # where the building zone starts

    stat: List[Mesh] = []
    solids: List[Solid] = []
    asphalt = np.array([0.16, 0.16, 0.17]) * rng.uniform(0.85, 1.15)
    stat.append(M.rect_xy(x0, x1, -road_half, road_half, 0.0, C["driveable_surface"], asphalt))
    white = (0.85, 0.85, 0.8)
    for side in (-1, 1):  # lane edge lines
        y = side * lane_half
        stat.append(M.rect_xy(x0, x1, y - 0.08, y + 0.08, 0.005, C["driveable_surface"], white))
    for xs in np.arange(x0, x1, 9.0):  # dashed centre line
        stat.append(M.rect_xy(xs, xs + 3.0, -0.07, 0.07, 0.005, C["driveable_surface"], white))
    if lanes == 2:
        for side in (-1, 1):
            for xs in np.arange(x0 + 4.5, x1, 9.0):
                stat.append(
                    M.rect_xy(
                        xs,
                        xs + 3.0,
                        side * LANE_WIDTH - 0.06,
                        side * LANE_WIDTH + 0.06,
                        0.005,
                        C["driveable_surface"],
                        white,
                    )
                )

    placer = _Placer()
    for side in (-1, 1):
        # kerb + sidewalk as a slab, top at SIDEWALK_HEIGHT
        y0, y1 = sorted((side * road_half, side * (road_half + sw)))
        stat.append(
            M.box(
                ((x0 + x1) / 2, (y0 + y1) / 2, SIDEWALK_HEIGHT / 2),
                (x1 - x0, y1 - y0, SIDEWALK_HEIGHT),
                0.0,
                C["sidewalk"],
                np.array([0.55, 0.54, 0.52]) * rng.uniform(0.9, 1.1),
                bottom=False,
            )
        )
        # strip of terrain / other_flat segments
        ya, yb = sorted((side * (road_half + sw), side * zone))
        x = x0
        while x < x1:
            seg = float(rng.uniform(15, 40))
            xe = min(x1, x + seg)
            if rng.random() < 0.45:
                stat.append(
                    M.rect_xy(x, xe, ya, yb, 0.0, C["other_flat"], np.array([0.35, 0.33, 0.3]) * rng.uniform(0.9, 1.2))
                )
            else:
                stat.append(
                    M.rect_xy(x, xe, ya, yb, 0.0, C["terrain"], np.array([0.25, 0.38, 0.12]) * rng.uniform(0.8, 1.2))
                )
            x = xe
        # building zone ground
        ya, yb = sorted((side * zone, side * WORLD_HALF_WIDTH))
        stat.append(M.rect_xy(x0, x1, ya, yb, 0.0, C["terrain"], np.array([0.3, 0.36, 0.15]) * rng.uniform(0.8, 1.2)))
        # buildings
        x = x0 + float(rng.uniform(0, 8))
        while x < x1:
            bw = float(rng.uniform(8, 25))
            depth = float(rng.uniform(8, 18))
            height = float(rng.uniform(5, 22))
            setback = float(rng.uniform(0.5, 4.0))
            yc = side * (zone + setback + depth / 2)
            cx = x + bw / 2
            if cx < x1:
                colour = rng.choice(
                    [(0.6, 0.55, 0.5), (0.7, 0.68, 0.62), (0.45, 0.3, 0.25), (0.55, 0.6, 0.65), (0.8, 0.78, 0.7)]
                )
                stat.append(M.box((cx, yc, height / 2), (bw, depth, height), 0.0, C["manmade"], colour, bottom=False))
                solids.append(
                    Solid(
                        "box",
                        np.array([cx, yc, height / 2]),
                        np.array([bw, depth, height]),
                        0.0,
                        C["manmade"],
                        "building",
                    )
                )
                placer.add(cx, yc, np.hypot(bw, depth) / 2)
            x += bw + float(rng.uniform(2, 12))
        # poles and signs on the sidewalk's road edge
        x = x0 + float(rng.uniform(0, 10))
        while x < x1:
            y = side * (road_half + 0.5)
            ph = float(rng.uniform(4.5, 8.0))
            stat.append(M.box((x, y, SIDEWALK_HEIGHT + ph / 2), (0.22, 0.22, ph), 0.0, C["manmade"], (0.5, 0.5, 0.5)))
            solids.append(
                Solid(
                    "box",
                    np.array([x, y, SIDEWALK_HEIGHT + ph / 2]),
                    np.array([0.22, 0.22, ph]),
                    0.0,
                    C["manmade"],
                    "object",
                )
            )
            placer.add(x, y, 0.4)
            x += float(rng.uniform(18, 35))
        # trees on the strip and in the zone, bushes
        n_trees = int((x1 - x0) / rng.uniform(9, 16))
        for _ in range(n_trees):
            x = float(rng.uniform(x0, x1))
            y = side * float(rng.uniform(road_half + sw + 1.5, WORLD_HALF_WIDTH - 2))
            r = float(rng.uniform(1.4, 2.6))
            if not placer.free(x, y, r):
                continue
            placer.add(x, y, r)
            trunk_h = float(rng.uniform(2.0, 3.2))
            tall = detail.random() < 0.5  # half the trees are tall: near the road they reach the top of the frame
            if tall:
                trunk_h *= float(detail.uniform(1.3, 1.8))
            stat.append(M.box((x, y, trunk_h / 2), (0.35, 0.35, trunk_h), 0.0, C["vegetation"], (0.3, 0.2, 0.1)))
            solids.append(
                Solid(
                    "box",
                    np.array([x, y, trunk_h / 2]),
                    np.array([0.35, 0.35, trunk_h]),
                    0.0,
                    C["vegetation"],
                    "object",
                )
            )
            radii = np.array([r, r, r * rng.uniform(0.8, 1.1)])
            if tall:
                radii[2] *= float(detail.uniform(1.4, 2.0))
            centre = np.array([x, y, trunk_h + radii[2] * 0.8])
            albedo = (
                np.array([0.1, 0.35, 0.08]) * rng.uniform(0.7, 1.3) * float(detail.uniform(0.3, 0.75))
            )  # canopies are dark
            _canopy(stat, solids, centre, radii, albedo, detail)
        for _ in range(int((x1 - x0) / rng.uniform(10, 20))):
            x = float(rng.uniform(x0, x1))
            y = side * float(rng.uniform(road_half + sw + 0.8, zone - 0.8))
            if not placer.free(x, y, 1.0):
                continue
            placer.add(x, y, 1.0)
            radii = np.array([rng.uniform(0.6, 1.1), rng.uniform(0.6, 1.1), rng.uniform(0.5, 0.8)])
            centre = np.array([x, y, radii[2] * 0.9])
            stat.append(M.ellipsoid(centre, radii, C["vegetation"], (0.12, 0.4, 0.1)))
            solids.append(Solid("ellipsoid", centre, radii * 0.95, 0.0, C["vegetation"], "object"))

    agents = _place_agents(
        cfg, rng, flavour, placer, ego, lanes, lane_half, road_half, sw, zone, parking_lane, (x0, x1), duration
    )
    sun = _sun_direction(lighting, rng)
    _street_trees(stat, solids, placer, road_half + sw, (x0, x1), detail)
    hills = _hills(x0, x1, detail)
    sky = draw_sky_style(lighting, np.random.default_rng([cfg.seed, scene_index, 2]))
    return World(
        M.merge(stat),
        solids,
        agents,
        ego,
        lighting,
        weather,
        noise_rate,
        flavour,
        sun,
        (x0, x1),
        road_half,
        notes={"lanes_per_direction": lanes, "parking_lane": parking_lane, "hills": len(hills)},
        sky=sky,
        backdrop=M.merge(hills),
    )


def _canopy(
    stat: List[Mesh],
    solids: List[Solid],
    centre: np.ndarray,
    radii: np.ndarray,
    albedo: np.ndarray,
    rng: np.random.Generator,
) -> None:
    """A tree crown as a core and 4 clumps bulging out of it (a lumpy silhouette, not one smooth
    blob), each a mesh and a solid; the clumps stay inside the crown's footprint."""
    core = radii * 0.8
    stat.append(M.ellipsoid(centre, core, C["vegetation"], albedo))
    solids.append(Solid("ellipsoid", centre, core * 0.95, 0.0, C["vegetation"], "object"))
    for _ in range(4):
        size = radii * rng.uniform(0.45, 0.6, 3)
        room = radii - size
        offset = rng.uniform(-1.0, 1.0, 3) * room * np.array([0.9, 0.9, 0.7])
        c = centre + offset
        stat.append(M.ellipsoid(c, size, C["vegetation"], albedo * float(rng.uniform(0.8, 1.25))))
        solids.append(Solid("ellipsoid", c, size * 0.95, 0.0, C["vegetation"], "object"))


def _street_trees(
    stat: List[Mesh],
    solids: List[Solid],
    placer: "_Placer",
    edge: float,
    xr: Tuple[float, float],
    rng: np.random.Generator,
) -> None:
    """A row of tall, dark street trees just beyond each sidewalk, every 8 to 16 m where there is room
    (placed after the agents, so they take no agent's place): from the street their crowns fill the
    top of the side cameras' frames, as real tree-lined streets do."""
    x0, x1 = xr
    for side in (-1, 1):
        x = x0 + float(rng.uniform(0, 8))
        while x < x1:
            r = float(rng.uniform(1.8, 3.0))
            y = side * (edge + 1.2)
            if placer.free(x, y, 0.5):
                placer.add(x, y, 0.5)  # the trunk's footprint: the crown overhangs the sidewalk
                trunk_h = float(rng.uniform(3.0, 4.0))
                stat.append(M.box((x, y, trunk_h / 2), (0.4, 0.4, trunk_h), 0.0, C["vegetation"], (0.25, 0.18, 0.1)))
                solids.append(
                    Solid(
                        "box",
                        np.array([x, y, trunk_h / 2]),
                        np.array([0.4, 0.4, trunk_h]),
                        0.0,
                        C["vegetation"],
                        "object",
                    )
                )
                radii = np.array([r, r, r * float(rng.uniform(1.3, 1.8))])
                centre = np.array([x, y, trunk_h + radii[2] * 0.75])
                albedo = np.array([0.04, 0.14, 0.035]) * float(rng.uniform(0.5, 1.1))
                _canopy(stat, solids, centre, radii, albedo, rng)
            x += float(rng.uniform(8.0, 16.0))


def _hills(x0: float, x1: float, rng: np.random.Generator) -> List[Mesh]:
    """Wooded hills beyond the street on either side (each with probability 0.6): 25 to 60 m high
    within 40 to 90 m of the world's edge, so that from the street they reach the top of the frame.
    Outside every label grid; dark, leaf-textured (the renderer textures green surfaces)."""
    out = []
    for side in (-1, 1):
        if rng.random() >= 0.6:
            continue
        height = float(rng.uniform(25.0, 60.0))
        reach = float(rng.uniform(40.0, 90.0))
        xs = np.linspace(x0 - 60.0, x1 + 60.0, 28)
        u = np.linspace(0.0, 1.0, 9)
        ys = side * (WORLD_HALF_WIDTH + 4.0 + reach * u)
        phase = rng.uniform(0, 2 * np.pi, 2)
        along = 1.0 + 0.25 * np.sin(xs / 37.0 + phase[0]) + 0.15 * np.sin(xs / 13.0 + phase[1])
        zs = height * np.sin(0.5 * np.pi * np.minimum(u * 1.4, 1.0))[:, None] * along[None, :]
        albedo = np.array([0.03, 0.08, 0.025]) * float(rng.uniform(0.7, 1.3))
        out.append(M.heightfield(xs, ys, zs, C["vegetation"], albedo))
    return out


def _sun_direction(lighting: str, rng: np.random.Generator) -> np.ndarray:
    elev = {"day": rng.uniform(35, 65), "dusk": rng.uniform(4, 10), "night": -20.0}[lighting]
    az = rng.uniform(0, 2 * np.pi)
    e = np.deg2rad(elev)
    return np.array([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.sin(e)])


def _place_agents(
    cfg, rng, flavour, placer: _Placer, ego: EgoPath, lanes, lane_half, road_half, sw, zone, parking_lane, xr, duration
) -> List[Agent]:
    x0, x1 = xr
    big = flavour == "large"
    # counts per class: (large-flavoured scene, small-flavoured scene), per 100 m of street
    per100 = {
        "car_moving": (4, 1.5),
        "car_parked": (6, 2.5),
        "truck": (2, 0.7),
        "bus": (1.3, 0.5),
        "trailer": (1.2, 0.5),
        "construction_vehicle": (0.9, 0.5),
        "pedestrian": (3, 16),
        "bicycle": (1, 5),
        "motorcycle": (1, 4),
        "traffic_cone": (3, 14),
        "barrier": (1.5, 6),
    }
    length = (x1 - x0) / 100.0
    n = {k: max(1, int(round(v[0 if big else 1] * length * rng.uniform(0.8, 1.2)))) for k, v in per100.items()}
    agents: List[Agent] = []

    def new_id() -> str:
        return f"agent-{len(agents) + 1}"

    def try_place(name, x, y, yaw, speed, z=0.0, attribute="", tries_ok=True) -> bool:
        l, w, _ = _AGENT_SIZES[name]
        r = np.hypot(l, w) / 2 * 1.1
        if speed == 0 and not placer.free(x, y, r):
            return False
        if speed == 0:
            placer.add(x, y, r)
        agents.append(make_agent(name, new_id(), (x, y), yaw, speed, rng, z, attribute))
        return True

    # Moving vehicles in the lanes that are not the ego's: oncoming lanes (+y), and the outer right lane
    # when there are two. All vehicles in one lane share a speed, so they never run into each other.
    lanes_free = [(k + 0.5) * LANE_WIDTH for k in range(lanes)] + ([-1.5 * LANE_WIDTH] if lanes == 2 else [])
    lane_speed = {y: float(rng.uniform(5, 10)) for y in lanes_free}
    movers = ["car_moving"] * n["car_moving"] + ["truck"] * (n["truck"] // 2 + 1) + ["bus"] * max(1, n["bus"] // 2)
    rng.shuffle(movers)
    occupied = {y: [] for y in lanes_free}
    for kind in movers:
        name = "car" if kind.startswith("car") else kind
        for _ in range(20):
            y = lanes_free[int(rng.integers(len(lanes_free)))]
            x = float(rng.uniform(x0 + 10, x1 - 10))
            l = _AGENT_SIZES[name][0]
            if all(abs(x - ox) > (l + ol) / 2 + 3 for ox, ol in occupied[y]):
                occupied[y].append((x, l))
                direction = 1.0 if y < 0 else -1.0
                agents.append(make_agent(name, new_id(), (x, y), 0.0 if direction > 0 else np.pi, lane_speed[y], rng))
                break

    def kerb_y(side):
        return side * (lane_half + 1.25) if parking_lane else side * (road_half + sw + 3.0)

    # parked vehicles: in the parking lane, or on the strip (other_flat / terrain) beside the sidewalk
    for name, count in (
        ("car", n["car_parked"]),
        ("truck", n["truck"] - n["truck"] // 2),
        ("trailer", n["trailer"]),
        ("bus", max(0, n["bus"] - 1)),
    ):
        for _ in range(count):
            for _ in range(30):
                side = int(rng.choice([-1, 1]))
                x = float(rng.uniform(x0 + 5, x1 - 5))
                if name in ("car",) and parking_lane:
                    y, yaw = kerb_y(side), 0.0 if side < 0 else np.pi
                else:
                    y = side * float(rng.uniform(road_half + sw + 2.0, zone - 2.0))
                    yaw = float(rng.choice([0.0, np.pi, np.pi / 2]))
                if try_place(name, x, y, yaw, 0.0):
                    break
    for _ in range(n["construction_vehicle"]):
        for _ in range(30):
            side = int(rng.choice([-1, 1]))
            if try_place(
                "construction_vehicle",
                float(rng.uniform(x0 + 5, x1 - 5)),
                side * float(rng.uniform(road_half + sw + 2.5, zone - 2.0)),
                float(rng.uniform(0, np.pi)),
                0.0,
            ):
                break
    # pedestrians on the sidewalks: half walk along them
    walk_speed = {-1: float(rng.uniform(1.0, 1.5)), 1: -float(rng.uniform(1.0, 1.5))}
    for _ in range(n["pedestrian"]):
        for _ in range(30):
            side = int(rng.choice([-1, 1]))
            x = float(rng.uniform(x0 + 5, x1 - 5))
            y = side * float(rng.uniform(road_half + 1.0, road_half + sw - 0.4))
            if rng.random() < 0.5:
                agents.append(
                    make_agent(
                        "pedestrian",
                        new_id(),
                        (x, y),
                        0.0 if walk_speed[side] > 0 else np.pi,
                        abs(walk_speed[side]),
                        rng,
                        SIDEWALK_HEIGHT,
                    )
                )
                break
            if try_place("pedestrian", x, y, float(rng.uniform(0, 2 * np.pi)), 0.0, SIDEWALK_HEIGHT):
                break
    # bicycles and motorcycles parked on the sidewalk's outer edge or at the kerb
    for name in ("bicycle", "motorcycle"):
        for _ in range(n[name]):
            for _ in range(30):
                side = int(rng.choice([-1, 1]))
                x = float(rng.uniform(x0 + 5, x1 - 5))
                if parking_lane and rng.random() < 0.4:
                    y, z, yaw = kerb_y(side), 0.0, 0.0
                else:
                    y, z, yaw = (
                        side * (road_half + sw - 0.5),
                        SIDEWALK_HEIGHT,
                        float(rng.choice([np.pi / 2, -np.pi / 2, 0.0])),
                    )
                if try_place(name, x, y, yaw, 0.0, z):
                    break
    # roadworks: cones and barriers at the kerb of the oncoming side, and around works on the strip
    for name in ("traffic_cone", "barrier"):
        for _ in range(n[name]):
            for _ in range(30):
                x = float(rng.uniform(x0 + 5, x1 - 5))
                if rng.random() < 0.5:
                    y = road_half - (0.5 if name == "traffic_cone" else 0.6)
                    z = 0.0
                else:
                    side = int(rng.choice([-1, 1]))
                    y, z = side * float(rng.uniform(road_half + sw + 1.0, zone - 1.0)), 0.0
                # a barrier's long side (its width) runs along the street at the kerb
                yaw = (
                    0.0
                    if name == "traffic_cone"
                    else (np.pi / 2 if z == 0.0 and abs(y) < road_half else float(rng.choice([0.0, np.pi / 2])))
                )
                if try_place(name, x, y, yaw, 0.0, z):
                    break
    return agents
