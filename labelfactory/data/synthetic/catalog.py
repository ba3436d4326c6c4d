"""What the synthetic world is made of: per-class sizes, densities, placement zones, materials.

Sizes are ``(l, w, h)`` in metres (``l`` along the heading), drawn per object from a normal
distribution around real-world means and clipped to ``mean * [1 - CLIP, 1 + CLIP]``.
Densities are objects per 100 m of road (both sides together); they are chosen so that car >
pedestrian > barrier > traffic_cone > truck > the rare classes, as in nuScenes annotations.
Cones and barriers come in clusters (rows along the road edge); their density counts objects,
not clusters.

The nuScenes tables the writer emits (category, attribute, visibility) are listed here as well,
with the official names, so the ``nuscenes`` adapter maps them like real data.
"""

from __future__ import annotations

from dataclasses import dataclass

from labelfactory.classes import CLASSES

#: Relative clip of sampled sizes around the mean.
SIZE_CLIP = 0.3


@dataclass(frozen=True)
class ClassSpec:
    """How one detection class is sized, how often it occurs and where it is placed.

    ``zones`` maps a placement zone (see :mod:`labelfactory.data.synthetic.scene`) to its
    probability. ``cluster`` > 0 places the class in rows of that mean length.
    ``reflectivity`` is the LiDAR intensity (0-255 scale) of its surfaces at normal incidence.
    """

    name: str
    category: str
    size_mean: tuple[float, float, float]
    size_std: tuple[float, float, float]
    density: float
    zones: dict[str, float]
    cluster: float = 0.0
    reflectivity: float = 20.0


CLASS_SPECS: dict[str, ClassSpec] = {
    spec.name: spec
    for spec in (
        ClassSpec("car", "vehicle.car", (4.6, 1.9, 1.7), (0.35, 0.1, 0.15), 8.0,
                  {"lane": 0.35, "parking": 0.4, "offroad": 0.25}, reflectivity=24.0),
        ClassSpec("truck", "vehicle.truck", (7.0, 2.5, 3.0), (1.2, 0.15, 0.3), 1.4,
                  {"lane": 0.4, "parking": 0.35, "offroad": 0.25}, reflectivity=30.0),
        ClassSpec("bus", "vehicle.bus.rigid", (11.0, 2.9, 3.5), (0.8, 0.08, 0.15), 0.3,
                  {"lane": 0.7, "parking": 0.3}, reflectivity=32.0),
        ClassSpec("trailer", "vehicle.trailer", (12.0, 2.9, 3.9), (1.5, 0.08, 0.2), 0.4,
                  {"parking": 0.4, "offroad": 0.6}, reflectivity=30.0),
        ClassSpec("construction_vehicle", "vehicle.construction", (6.4, 2.9, 3.2), (0.9, 0.2, 0.3), 0.3,
                  {"parking": 0.2, "offroad": 0.8}, reflectivity=40.0),
        ClassSpec("pedestrian", "human.pedestrian.adult", (0.7, 0.7, 1.75), (0.08, 0.08, 0.1), 5.0,
                  {"sidewalk": 0.8, "offroad": 0.2}, reflectivity=14.0),
        ClassSpec("motorcycle", "vehicle.motorcycle", (2.1, 0.8, 1.5), (0.15, 0.08, 0.1), 0.35,
                  {"lane": 0.4, "kerb": 0.6}, reflectivity=26.0),
        ClassSpec("bicycle", "vehicle.bicycle", (1.7, 0.6, 1.3), (0.1, 0.06, 0.12), 0.35,
                  {"lane": 0.3, "kerb": 0.7}, reflectivity=18.0),
        ClassSpec("traffic_cone", "movable_object.trafficcone", (0.4, 0.4, 1.0), (0.05, 0.05, 0.12), 2.4,
                  {"edge": 0.8, "offroad": 0.2}, cluster=4.0, reflectivity=110.0),
        ClassSpec("barrier", "movable_object.barrier", (0.5, 2.5, 1.0), (0.06, 0.25, 0.08), 3.2,
                  {"edge": 0.8, "offroad": 0.2}, cluster=4.5, reflectivity=45.0),
    )
}
assert tuple(CLASS_SPECS) == CLASSES, "CLASS_SPECS must list labelfactory.classes.CLASSES in order"

#: LiDAR reflectivity (0-255) of the ground materials of :mod:`labelfactory.data.synthetic.road`.
GROUND_REFLECTIVITY: dict[str, float] = {
    "asphalt": 14.0,
    "marking": 90.0,
    "kerb": 30.0,
    "sidewalk": 28.0,
    "grass": 22.0,
    "lot": 16.0,
}

#: The 23 official nuScenes v1.0 object categories with their lidarseg ``index``.
NUSCENES_CATEGORIES: tuple[tuple[str, int, str], ...] = (
    ("human.pedestrian.adult", 2, "Adult subcategory."),
    ("human.pedestrian.child", 3, "Child subcategory."),
    ("human.pedestrian.wheelchair", 8, "Wheelchairs."),
    ("human.pedestrian.stroller", 7, "Strollers."),
    ("human.pedestrian.personal_mobility", 5, "A small, low-speed personal mobility device."),
    ("human.pedestrian.police_officer", 6, "Police officer."),
    ("human.pedestrian.construction_worker", 4, "Construction worker."),
    ("animal", 1, "All animals, e.g. cats, rats, dogs, deer, birds."),
    ("vehicle.car", 17, "Vehicle designed primarily for personal use, e.g. sedans, SUVs, vans."),
    ("vehicle.motorcycle", 21, "Gasoline or electric powered 2-wheeled vehicle designed to move rapidly."),
    ("vehicle.bicycle", 14, "Human or electric powered 2-wheeled vehicle designed to travel at lower speeds."),
    ("vehicle.bus.bendy", 15, "Bendy bus subcategory."),
    ("vehicle.bus.rigid", 16, "Rigid bus subcategory."),
    ("vehicle.truck", 23, "Vehicles primarily designed to haul cargo including pick-ups and lorries."),
    ("vehicle.construction", 18, "Vehicles primarily designed for construction, e.g. excavators, loaders."),
    ("vehicle.emergency.ambulance", 19, "All types of ambulances."),
    ("vehicle.emergency.police", 20, "All types of police vehicles."),
    ("vehicle.trailer", 22, "Any vehicle trailer, both for trucks, cars and bikes."),
    ("movable_object.barrier", 9, "Temporary road barrier placed in the scene to redirect traffic."),
    ("movable_object.trafficcone", 12, "All types of traffic cones."),
    ("movable_object.pushable_pullable", 11, "Objects that a pedestrian may push or pull, e.g. dollies, wheel barrows."),
    ("movable_object.debris", 10, "Movable object that is left on the driveable surface."),
    ("static_object.bicycle_rack", 13, "Area or device intended to park or secure the bicycles in a row."),
)

#: The 8 official nuScenes attributes.
NUSCENES_ATTRIBUTES: tuple[tuple[str, str], ...] = (
    ("vehicle.moving", "Vehicle is moving."),
    ("vehicle.stopped", "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move."),
    ("vehicle.parked", "Vehicle is stationary (usually for longer duration) with no immediate intent to move."),
    ("cycle.with_rider", "There is a rider on the bicycle or motorcycle."),
    ("cycle.without_rider", "There is NO rider on the bicycle or motorcycle."),
    ("pedestrian.sitting_lying_down", "The human is sitting or lying down."),
    ("pedestrian.standing", "The human is standing."),
    ("pedestrian.moving", "The human is moving."),
)

#: Official visibility levels: (token, level, description, upper bound of the visible fraction).
NUSCENES_VISIBILITY: tuple[tuple[str, str, str, float], ...] = (
    ("1", "v0-40", "visibility of whole object is between 0 and 40%", 0.4),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%", 0.6),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%", 0.8),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%", 1.0),
)
