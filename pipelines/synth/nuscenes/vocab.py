"""The fixed nuScenes v1.0 vocabulary: categories (with their nuScenes-lidarseg ``index``), attributes
and visibility levels, with the real names and descriptions.

The generator picks box categories and attributes from these names; ``tables.py`` writes them
as the ``category``, ``attribute`` and ``visibility`` tables.
"""

from __future__ import annotations

from typing import Dict, Optional, Tuple

# (lidarseg index, name, description), in index order as nuScenes-lidarseg's category.json.
CATEGORIES: Tuple[Tuple[int, str, str], ...] = (
    (
        0,
        "noise",
        "Any lidar return that does not correspond to a physical object, such as dust, vapor, noise, "
        "fog, raindrops, smoke and reflections.",
    ),
    (1, "animal", "All animals, e.g. cats, rats, dogs, deer, birds."),
    (2, "human.pedestrian.adult", "Adult subcategory."),
    (3, "human.pedestrian.child", "Child subcategory."),
    (4, "human.pedestrian.construction_worker", "Construction worker"),
    (
        5,
        "human.pedestrian.personal_mobility",
        "A small electric or self-propelled vehicle, e.g. skateboard, "
        "segway, or scooters, on which the person typically travels in a upright position. Driver and (if "
        "applicable) rider should be included in the bounding box along with the vehicle.",
    ),
    (6, "human.pedestrian.police_officer", "Police officer."),
    (7, "human.pedestrian.stroller", "Strollers. If a person is in the stroller, include in the annotation."),
    (8, "human.pedestrian.wheelchair", "Wheelchairs. If a person is in the wheelchair, include in the annotation."),
    (
        9,
        "movable_object.barrier",
        "Temporary road barrier placed in the scene in order to redirect traffic. "
        "Commonly used at construction sites. This includes concrete barrier, metal barrier and water barrier. "
        "No fences.",
    ),
    (
        10,
        "movable_object.debris",
        "Movable object that is left on the driveable surface that is too large to "
        "be driven over safely, e.g tree branch, full trash bag etc.",
    ),
    (
        11,
        "movable_object.pushable_pullable",
        "Objects that a pedestrian may push or pull. For example dolleys, "
        "wheel barrows, garbage-bins, or shopping carts.",
    ),
    (12, "movable_object.trafficcone", "All types of traffic cone."),
    (
        13,
        "static_object.bicycle_rack",
        "Area or device intended to park or secure the bicycles in a row. It "
        "includes all the bikes parked in it and any empty slots that are intended for parking bikes.",
    ),
    (
        14,
        "vehicle.bicycle",
        "Human or electric powered 2-wheeled vehicle designed to travel at lower speeds "
        "either on road surface, sidewalks or bike paths.",
    ),
    (15, "vehicle.bus.bendy", "Bendy bus subcategory. Annotate each section of the bendy bus individually."),
    (16, "vehicle.bus.rigid", "Rigid bus subcategory."),
    (
        17,
        "vehicle.car",
        "Vehicle designed primarily for personal use, e.g. sedans, hatch-backs, wagons, vans, "
        "mini-vans, SUVs and jeeps. If the vehicle is designed to carry more than 10 people use vehicle.bus. If "
        "it is primarily designed to haul cargo use vehicle.truck.",
    ),
    (
        18,
        "vehicle.construction",
        "Vehicles primarily designed for construction. Typically very slow moving or "
        "stationary. Cranes and extremities of construction vehicles are only included in annotations if they "
        "interfere with traffic. Trucks used to haul rocks or building materials are considered vehicle.truck "
        "rather than construction vehicles.",
    ),
    (19, "vehicle.emergency.ambulance", "All types of ambulances."),
    (20, "vehicle.emergency.police", "All types of police vehicles including police bicycles and motorcycles."),
    (
        21,
        "vehicle.motorcycle",
        "Gasoline or electric powered 2-wheeled vehicle designed to move rapidly (at the "
        "speed of standard cars) on the road surface. This category includes all motorcycles, vespas and "
        "scooters.",
    ),
    (22, "vehicle.trailer", "Any vehicle trailer, both for trucks, cars and bikes."),
    (
        23,
        "vehicle.truck",
        "Vehicles primarily designed to haul cargo including pick-ups, lorrys, trucks and "
        "semi-tractors. Trailers hauled after a semi-tractor should be labeled as vehicle.trailer",
    ),
    (
        24,
        "flat.driveable_surface",
        "All paved or unpaved surfaces that a car can drive on with no concern of traffic rules.",
    ),
    (
        25,
        "flat.other",
        "All other forms of horizontal ground-level structures that do not belong to any of "
        "driveable_surface, curb, sidewalk and terrain. Includes elevated parts of traffic islands, delimiters, "
        "rail tracks, stairs with at most 3 steps and larger bodies of water (lakes, rivers).",
    ),
    (
        26,
        "flat.sidewalk",
        "Sidewalk, pedestrian walkways, bike paths, etc. Part of the ground designated for "
        "pedestrians or cyclists. Sidewalks do **not** have to be next to a road.",
    ),
    (
        27,
        "flat.terrain",
        "Natural horizontal surfaces such as ground level horizontal vegetation (< 20 cm "
        "tall), grass, rolling hills, soil, sand and gravel.",
    ),
    (
        28,
        "static.manmade",
        "Includes man-made structures but not limited to: buildings, walls, guard rails, "
        "fences, poles, drainages, hydrants, flags, banners, street signs, electric circuit boxes, traffic "
        "lights, parking meters and stairs with more than 3 steps.",
    ),
    (
        29,
        "static.other",
        "Points in the background that are not distinguishable, or objects that do not match any of the above labels.",
    ),
    (
        30,
        "static.vegetation",
        "Any vegetation in the frame that is higher than the ground, including bushes, "
        "plants, potted plants, trees, etc. Only tall grass (> 20cm) is part of this, ground level grass is part "
        "of `terrain`.",
    ),
    (
        31,
        "vehicle.ego",
        "The vehicle on which the cameras, radar and lidar are mounted, that is sometimes "
        "visible at the bottom of the image.",
    ),
)
CATEGORY_INDEX: Dict[str, int] = {name: index for index, name, _ in CATEGORIES}

# The 23 categories that carry boxes in nuScenes: everything but noise, flat.*, static.* and the ego.
BOX_CATEGORIES: Tuple[str, ...] = tuple(
    name
    for _, name, _ in CATEGORIES
    if name not in ("noise", "vehicle.ego") and not name.startswith(("flat.", "static."))
)

# (name, description), the 8 nuScenes attributes.
ATTRIBUTES: Tuple[Tuple[str, str], ...] = (
    ("vehicle.moving", "Vehicle is moving."),
    ("vehicle.stopped", "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move."),
    ("vehicle.parked", "Vehicle is stationary (usually for longer duration) with no immediate intent to move."),
    ("cycle.with_rider", "There is a rider on the bicycle or motorcycle."),
    ("cycle.without_rider", "There is NO rider on the bicycle or motorcycle."),
    ("pedestrian.sitting_lying_down", "The human is sitting or lying down."),
    ("pedestrian.standing", "The human is standing."),
    ("pedestrian.moving", "The human is moving."),
)
ATTRIBUTE_NAMES: Tuple[str, ...] = tuple(name for name, _ in ATTRIBUTES)

# (token, level, description): nuScenes uses the literal tokens "1".."4".
VISIBILITIES: Tuple[Tuple[str, str, str], ...] = (
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
)
VISIBILITY_TOKENS: Tuple[str, ...] = tuple(token for token, _, _ in VISIBILITIES)


def attribute_family(category: str) -> Optional[str]:
    """The attribute prefix nuScenes annotates for a box category (``"vehicle"``, ``"cycle"``,
    ``"pedestrian"``), or None where the category takes no attribute (barriers, cones, animals, ...)."""
    if category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return "cycle"
    if category.startswith("vehicle."):
        return "vehicle"
    if category.startswith("human.pedestrian."):
        return "pedestrian"
    return None
