"""Procedural street scenes: a road along x with the sensor's car in its right lane.

A scene is a list of labelled parts (class, instance id, moving flag, mesh). The street's shape
(road width, sidewalks, parking, building rows) comes from the sequence's random generator, the
objects on it from the scan's, so scans of one sequence share a kind of street.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pcal.sim import catalogue as cat
from pcal.sim.classes import CODE
from pcal.sim.shapes import Mesh, box, height_field

CURB_HEIGHT = 0.12


@dataclass(frozen=True)
class SceneStats:
    """What a domain's streets look like: sizes, and expected object counts per scene."""

    catalogue: str = "real"
    road_width: tuple[float, float] = (7.0, 12.0)
    building_height: tuple[float, float] = (5.0, 22.0)
    building_setback: tuple[float, float] = (0.0, 8.0)
    parking_share: float = 0.7
    lane_markings: bool = True
    trees_per_100m: float = 24.0
    hedge_share: float = 0.4
    fence_share: float = 0.3
    street_closed: float = 0.6
    parked_car_share: float = 0.6
    moving_cars: float = 2.0
    trucks: float = 0.5
    buses: float = 0.2
    persons: float = 2.0
    bicyclists: float = 0.4
    motorcyclists: float = 0.15
    bicycles: float = 0.6
    motorcycles: float = 0.3
    signs: float = 2.5
    garbage_cans: float = 0.3
    cones: float = 0.2
    ego_vehicle: bool = True


@dataclass(frozen=True)
class Part:
    """One labelled mesh of a scene."""

    code: int
    instance: int
    moving: bool
    mesh: Mesh


@dataclass(frozen=True)
class Street:
    """The fixed shape of a sequence's street."""

    road_half: float
    shoulder: float
    sidewalk: float
    parking_sides: tuple[bool, bool]

    @property
    def sidewalk_inner(self) -> float:
        """|y| where the curb starts."""
        return self.road_half + self.shoulder

    @property
    def sidewalk_outer(self) -> float:
        """|y| where the sidewalk ends and terrain starts."""
        return self.sidewalk_inner + self.sidewalk

    @property
    def sensor_y(self) -> float:
        """y of the sensor: the middle of the right lane."""
        return -self.road_half / 2


def make_street(rng: np.random.Generator, stats: SceneStats) -> Street:
    """Draw a sequence's street."""
    parking = (bool(rng.random() < stats.parking_share), bool(rng.random() < stats.parking_share))
    return Street(road_half=rng.uniform(*stats.road_width) / 2,
                  shoulder=2.5 if any(parking) else 0.5,
                  sidewalk=rng.uniform(2.0, 4.5), parking_sides=parking)


class _Builder:
    def __init__(self) -> None:
        self.parts: list[Part] = []
        self._instance = 0

    def stuff(self, sim_class: str, mesh: Mesh) -> None:
        self.parts.append(Part(CODE[sim_class], 0, False, mesh))

    def thing(self, parts: cat.Parts, moving: bool = False) -> None:
        self._instance += 1
        for sim_class, mesh in parts:
            self.parts.append(Part(CODE[sim_class], self._instance, moving, mesh))


def _ground(b: _Builder, rng, street: Street, stats: SceneStats, extent: float) -> list[float]:
    """Road, lane markings, shoulders / parking, sidewalks and bumpy terrain.

    Returns the x centres of parking bays.
    """
    length = 2 * extent
    b.stuff("road", box((length, 2 * street.road_half, 0.3), (0, 0, -0.3)))
    if stats.lane_markings:
        dashes = [box((3.0, 0.15, 0.01), (x, 0, 0)) for x in np.arange(-extent, extent, 9.0)]
        b.stuff("lane-marking", Mesh.merge(dashes))
    bays = []
    for side, has_parking in zip((1, -1), street.parking_sides):
        y = side * (street.road_half + street.shoulder / 2)
        x = -extent
        while x < extent:
            run = rng.uniform(8, 30)
            parking = has_parking and rng.random() < 0.7
            b.stuff("parking" if parking else "road",
                    box((run, street.shoulder, 0.3), (x + run / 2, y, -0.3)))
            if parking:
                bays += [(cx, side) for cx in np.arange(x + 3, x + run - 2.5, 6.0)]
            x += run
        y_sw = side * (street.sidewalk_inner + street.sidewalk / 2)
        b.stuff("sidewalk", box((length, street.sidewalk, 0.3 + CURB_HEIGHT), (0, y_sw, -0.3)))
        ys = np.linspace(street.sidewalk_outer, extent, max(2, int(extent / 2)))
        xs = np.linspace(-extent, extent, max(2, int(extent)))
        amp, kx, ky, phase = rng.uniform(0.1, 0.4), rng.uniform(0.05, 0.2), \
            rng.uniform(0.05, 0.3), rng.uniform(0, 2 * np.pi, 2)
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        ramp = np.clip((gy - street.sidewalk_outer) / 3.0, 0, 1)
        z = CURB_HEIGHT + amp * ramp * (np.sin(kx * gx + phase[0]) * np.sin(ky * gy + phase[1])
                                        + 1) / 2
        b.stuff("terrain", height_field(xs, side * ys, z - 0.02))
    return bays


def _buildings(b: _Builder, rng, street: Street, stats: SceneStats, extent: float) -> list:
    """Building rows along both sides; returns the free terrain runs (x0, x1, side, y)."""
    free = []
    for side in (1, -1):
        x = -extent
        while x < extent:
            length = rng.uniform(8, 30)
            gap = rng.uniform(0, 6) if rng.random() < 0.7 else rng.uniform(8, 20)
            setback = rng.uniform(*stats.building_setback)
            depth, height = rng.uniform(8, 16), rng.uniform(*stats.building_height)
            y0 = street.sidewalk_outer + setback
            b.stuff("building", box((length, depth, height), (x + length / 2,
                                                              side * (y0 + depth / 2), 0)))
            if rng.random() < 0.3:  # an annex: L-shaped footprint
                b.stuff("building", box((length * 0.4, depth * 0.5, height * 0.6),
                                        (x + length * 0.8, side * (y0 - depth * 0.2), 0)))
            if setback > 2.5:
                free.append((x, x + length, side, street.sidewalk_outer + setback * 0.5))
            free.append((x + length, x + length + gap, side, street.sidewalk_outer + 2.0))
            x += length + gap
    for end in (1, -1):  # a building across the street closes the view
        if rng.random() < stats.street_closed:
            xe = end * rng.uniform(0.45 * extent, 0.85 * extent)
            size = (rng.uniform(10, 20), 2 * extent, rng.uniform(*stats.building_height))
            b.stuff("building", box(size, (xe + end * 10, 0, 0)))
    return free


def _roadside(b: _Builder, rng, street: Street, stats: SceneStats, extent: float,
              free: list) -> None:
    """Fences, trees, bushes, poles and signs."""
    style = stats.catalogue
    for x0, x1, side, y in free:
        if rng.random() < stats.fence_share and x1 - x0 > 3:
            b.stuff("fence", box((x1 - x0, 0.05, rng.uniform(1.0, 2.0)),
                                 ((x0 + x1) / 2, side * (y + 1.0), CURB_HEIGHT)))
        if rng.random() < stats.hedge_share and x1 - x0 > 3:
            b.stuff("vegetation", box((x1 - x0 - 1, rng.uniform(0.6, 1.5), rng.uniform(0.8, 2.0)),
                                      ((x0 + x1) / 2, side * (y + 0.2), CURB_HEIGHT)))
        for x in np.arange(x0 + 1.5, x1 - 1.0, rng.uniform(3.0, 6.0)):
            if rng.random() < 0.4:
                b.thing(cat.bush(rng, x, side * (y + rng.uniform(-0.5, 1.5)), CURB_HEIGHT))
    n_trees = rng.poisson(stats.trees_per_100m * extent / 50)
    for _ in range(n_trees):
        side = rng.choice((1, -1))
        x = rng.uniform(-extent, extent)
        y = side * (street.sidewalk_outer - rng.uniform(0.4, 1.0))
        b.thing(cat.tree(rng, x, y, style, CURB_HEIGHT))
    for x in np.arange(-extent, extent, rng.uniform(18, 35)):
        side = rng.choice((1, -1))
        b.thing(cat.pole(rng, x, side * (street.sidewalk_inner + 0.4), CURB_HEIGHT))
    for _ in range(rng.poisson(stats.signs)):
        side = rng.choice((1, -1))
        b.thing(cat.traffic_sign(rng, rng.uniform(-extent * 0.6, extent * 0.6),
                                 side * (street.sidewalk_inner + 0.3), 0.0, CURB_HEIGHT))


def _on_sidewalk(rng, street: Street, extent: float, reach: float = 0.6):
    side = rng.choice((1, -1))
    y = side * (street.sidewalk_inner + rng.uniform(0.5, street.sidewalk - 0.4))
    return rng.uniform(-extent * reach, extent * reach), y


def _traffic(b: _Builder, rng, street: Street, stats: SceneStats, extent: float,
             bays: list) -> None:
    """Parked and moving vehicles, people, riders, and small street objects."""
    style = stats.catalogue
    for x, side in bays:
        if rng.random() < stats.parked_car_share:
            y = side * (street.road_half + street.shoulder / 2)
            b.thing(cat.car(rng, x, y, rng.normal(0, 0.04), style))
    lanes = (street.sensor_y, -street.sensor_y)
    taken: list[tuple[float, float]] = [(0.0, street.sensor_y)]  # the sensor's own car
    kinds = ([cat.car] * max(1, rng.poisson(stats.moving_cars))  # a street has traffic
             + [cat.truck] * rng.poisson(stats.trucks) + [cat.bus] * rng.poisson(stats.buses))
    for build in kinds:
        for _ in range(5):  # a few tries at a free place in a lane
            lane = lanes[int(rng.integers(2))]
            x = rng.uniform(-extent * 0.7, extent * 0.7)
            if not any(abs(x - tx) < 14 and ty == lane for tx, ty in taken):
                taken.append((x, lane))
                yaw = 0.0 if lane == street.sensor_y else np.pi
                b.thing(build(rng, x, lane, yaw, style), moving=True)
                break
    for _ in range(rng.poisson(stats.persons)):
        b.thing(cat.person(rng, *_on_sidewalk(rng, street, extent), style, z=CURB_HEIGHT),
                moving=bool(rng.random() < 0.5))
    for build, count in ((cat.bicyclist, stats.bicyclists),
                         (cat.motorcyclist, stats.motorcyclists)):
        for _ in range(rng.poisson(count)):
            side = rng.choice((1, -1))
            x = rng.uniform(-extent * 0.5, extent * 0.5)
            if abs(x) < 5:
                continue
            b.thing(build(rng, x, side * (street.road_half - 0.8), 0.0 if side < 0 else np.pi,
                          style), moving=True)
    for build, count in ((cat.bicycle, stats.bicycles), (cat.motorcycle, stats.motorcycles)):
        for _ in range(rng.poisson(count)):
            x, y = _on_sidewalk(rng, street, extent)
            parts = build(rng, x, y, np.pi / 2, style)
            b.thing([(c, Mesh(m.vertices + np.float32([0, 0, CURB_HEIGHT]), m.triangles))
                     for c, m in parts])
    for build, count in ((cat.garbage_can, stats.garbage_cans), (cat.traffic_cone, stats.cones)):
        for _ in range(rng.poisson(count)):
            b.thing(build(rng, *_on_sidewalk(rng, street, extent), CURB_HEIGHT))


def build_scene(street: Street, rng: np.random.Generator, stats: SceneStats,
                extent: float) -> list[Part]:
    """All labelled parts of one scan's scene, within ``extent`` metres of the sensor."""
    b = _Builder()
    if stats.ego_vehicle:  # the car carrying the sensor: body, and the roof below the sensor
        b.stuff("ego-vehicle", Mesh.merge([
            box((4.5, 1.8, 1.0), (0.2, street.sensor_y, 0.0)),
            box((1.0, 1.0, 1.45), (0.0, street.sensor_y, 0.0))]))
    bays = _ground(b, rng, street, stats, extent)
    free = _buildings(b, rng, street, stats, extent)
    _roadside(b, rng, street, stats, extent, free)
    _traffic(b, rng, street, stats, extent, bays)
    return b.parts
