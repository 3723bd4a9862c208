"""Objects of the street scenes, as labelled meshes, in two catalogues.

``real`` stands for the real-sensor domains (boxy cars with cabins and wheels, round canopies);
``synthetic`` for SynLiDAR's virtual world (rounded cars, conifer trees, blockier people, other
sizes). Each builder returns ``[(sim_class, Mesh), ...]`` for one object standing at ``(x, y)``
with heading ``yaw``.
"""

from __future__ import annotations

import numpy as np

from pcal.sim.shapes import Mesh, box, cone, cylinder, ellipsoid, wheel

Parts = list[tuple[str, Mesh]]


def _offset(x: float, y: float, yaw: float, dx: float, dy: float = 0.0) -> tuple[float, float]:
    """(x, y) moved by (dx, dy) in the object's frame."""
    c, s = np.cos(yaw), np.sin(yaw)
    return x + c * dx - s * dy, y + s * dx + c * dy


def car(rng, x, y, yaw, style: str, z: float = 0.0) -> Parts:
    """A passenger car."""
    if style == "synthetic":
        length, width = rng.uniform(4.4, 5.2), rng.uniform(1.9, 2.1)
        body = ellipsoid((length / 2, width / 2, 0.55), (x, y, z + 0.75), yaw)
        skirt = box((length * 0.9, width * 0.95, 0.35), (x, y, z + 0.15), yaw)
        return [("car", Mesh.merge([body, skirt]))]
    length, width = rng.uniform(3.8, 4.7), rng.uniform(1.65, 1.85)
    height = rng.uniform(0.65, 0.8)
    parts = [box((length, width, height), (x, y, z + 0.3), yaw),
             box((length * 0.55, width * 0.92, rng.uniform(0.45, 0.6)),
                 (*_offset(x, y, yaw, -0.15 * length), z + 0.3 + height), yaw)]
    for dx in (0.33 * length, -0.33 * length):
        for dy in (0.45 * width, -0.45 * width):
            parts.append(wheel(0.32, 0.22, (*_offset(x, y, yaw, dx, dy), z + 0.32), yaw))
    return [("car", Mesh.merge(parts))]


def truck(rng, x, y, yaw, style: str) -> Parts:
    """A truck: cab and cargo box."""
    length = rng.uniform(6.5, 9.5) if style == "real" else rng.uniform(8.0, 11.0)
    width, height = 2.4, rng.uniform(3.0, 3.8)
    cab = box((2.0, width, 2.6), (*_offset(x, y, yaw, length / 2 - 1.0), 0.4), yaw)
    cargo = box((length - 2.3, width, height), (*_offset(x, y, yaw, -1.15), 0.6), yaw)
    return [("truck", Mesh.merge([cab, cargo]))]


def bus(rng, x, y, yaw, style: str) -> Parts:
    """A bus."""
    length = rng.uniform(10.5, 12.5)
    body = box((length, 2.5, 2.9), (x, y, 0.35), yaw)
    if style == "synthetic":
        body = Mesh.merge([body, ellipsoid((length / 2, 1.25, 0.4), (x, y, 3.2), yaw)])
    return [("bus", body)]


def _two_wheeler(x, y, yaw, radius, length, frame_height, frame_width) -> Mesh:
    parts = [wheel(radius, 0.06, (*_offset(x, y, yaw, d), radius), yaw)
             for d in (length / 2 - radius, -(length / 2 - radius))]
    parts.append(box((length * 0.7, frame_width, 0.1), (x, y, frame_height), yaw))
    return Mesh.merge(parts)


def bicycle(rng, x, y, yaw, style: str, label: str = "bicycle") -> Parts:
    """A bicycle (``label`` 'ridden-bicycle' when someone rides it)."""
    return [(label, _two_wheeler(x, y, yaw, 0.34, 1.75, 0.75, 0.06))]


def motorcycle(rng, x, y, yaw, style: str, label: str = "motorcycle") -> Parts:
    """A motorcycle (``label`` 'ridden-motorcycle' when ridden)."""
    bike = Mesh.merge([_two_wheeler(x, y, yaw, 0.32, 2.1, 0.5, 0.3),
                       box((1.0, 0.35, 0.45), (x, y, 0.45), yaw)])
    return [(label, bike)]


def person(rng, x, y, style: str, label: str = "person", z: float = 0.0) -> Parts:
    """A standing or walking person (``label`` 'bicyclist' etc. for riders)."""
    height = rng.uniform(1.55, 1.9)
    if style == "synthetic":
        torso = box((0.3, 0.45, height * 0.8), (x, y, z), rng.uniform(0, np.pi))
        head = box((0.22, 0.22, height * 0.2), (x, y, z + height * 0.8))
        return [(label, Mesh.merge([torso, head]))]
    body = cylinder(0.2, height * 0.85, (x, y, z))
    head = ellipsoid((0.11, 0.11, 0.13), (x, y, z + height * 0.85 + 0.1))
    return [(label, Mesh.merge([body, head]))]


def bicyclist(rng, x, y, yaw, style: str) -> Parts:
    """A person riding a bicycle."""
    return (bicycle(rng, x, y, yaw, style, "ridden-bicycle")
            + person(rng, x, y, style, "bicyclist", z=0.7))


def motorcyclist(rng, x, y, yaw, style: str) -> Parts:
    """A person riding a motorcycle."""
    return (motorcycle(rng, x, y, yaw, style, "ridden-motorcycle")
            + person(rng, x, y, style, "motorcyclist", z=0.55))


def tree(rng, x, y, style: str, z: float = 0.0) -> Parts:
    """A tree: trunk and canopy (round for ``real``, a cone for ``synthetic``)."""
    trunk_h = rng.uniform(1.6, 3.5)
    trunk_r = rng.uniform(0.12, 0.3)
    if style == "synthetic":
        canopy = cone(rng.uniform(1.2, 2.4), rng.uniform(4.0, 8.0), (x, y, z + trunk_h * 0.7))
    else:
        r = rng.uniform(1.5, 3.5)
        canopy = ellipsoid((r, r * rng.uniform(0.8, 1.2), r * rng.uniform(0.7, 1.1)),
                           (x, y, z + trunk_h + r * 0.6))
    return [("trunk", cylinder(trunk_r, trunk_h + 0.5, (x, y, z))), ("vegetation", canopy)]


def bush(rng, x, y, z: float = 0.0) -> Parts:
    """A bush."""
    r = rng.uniform(0.5, 1.3)
    return [("vegetation", ellipsoid((r, r * rng.uniform(0.7, 1.4), r * 0.7), (x, y, z + r * 0.4)))]


def pole(rng, x, y, z: float = 0.0) -> Parts:
    """A street-light pole."""
    return [("pole", cylinder(rng.uniform(0.08, 0.14), rng.uniform(5.0, 8.0), (x, y, z)))]


def traffic_sign(rng, x, y, yaw, z: float = 0.0) -> Parts:
    """A traffic sign: its pole and its plate."""
    height = rng.uniform(2.0, 2.8)
    plate = box((0.05, rng.uniform(0.5, 0.8), rng.uniform(0.5, 0.8)), (x, y, z + height), yaw)
    return [("pole", cylinder(0.04, height + 0.3, (x, y, z))), ("traffic-sign", plate)]


def garbage_can(rng, x, y, z: float = 0.0) -> Parts:
    """A garbage can."""
    return [("garbage-can", cylinder(rng.uniform(0.3, 0.45), rng.uniform(0.9, 1.2), (x, y, z)))]


def traffic_cone(rng, x, y, z: float = 0.0) -> Parts:
    """A traffic cone."""
    return [("cone", cone(0.18, rng.uniform(0.5, 0.75), (x, y, z)))]
