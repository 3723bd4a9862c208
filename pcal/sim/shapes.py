"""Triangle-mesh primitives from Open3D, placed with numpy.

Open3D makes each unit primitive once (box, cylinder, sphere, cone); a placed shape is its
vertices scaled, rotated about z and moved, as float32 vertices and uint32 triangles.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np


@dataclass(frozen=True)
class Mesh:
    """Vertices (V, 3) float32 and triangles (T, 3) uint32."""

    vertices: np.ndarray
    triangles: np.ndarray

    @staticmethod
    def merge(meshes: list[Mesh]) -> Mesh:
        """One mesh holding all of ``meshes``."""
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
        return Mesh(np.concatenate([m.vertices for m in meshes]),
                    np.concatenate([m.triangles + np.uint32(o)
                                    for m, o in zip(meshes, offsets)]))

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned (min corner, max corner)."""
        return self.vertices.min(axis=0), self.vertices.max(axis=0)


def _arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    return (np.asarray(mesh.vertices, dtype=np.float32),
            np.asarray(mesh.triangles, dtype=np.uint32))


@cache
def _unit(kind: str, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """A unit primitive centred on the z axis with its base at z = 0 (sphere: centred)."""
    import open3d as o3d  # heavy: loaded on first use

    if kind == "box":
        v, t = _arrays(o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 1.0))
        return v - np.float32([0.5, 0.5, 0.0]), t
    if kind == "cylinder":
        v, t = _arrays(o3d.geometry.TriangleMesh.create_cylinder(1.0, 1.0, resolution, 1))
        return v + np.float32([0, 0, 0.5]), t
    if kind == "sphere":
        return _arrays(o3d.geometry.TriangleMesh.create_sphere(1.0, resolution))
    if kind == "cone":
        return _arrays(o3d.geometry.TriangleMesh.create_cone(1.0, 1.0, resolution))
    raise ValueError(kind)


def _place(kind: str, scale, position, yaw: float = 0.0, resolution: int = 12) -> Mesh:
    v, t = _unit(kind, resolution)
    v = v * np.asarray(scale, dtype=np.float32)
    if yaw:
        c, s = np.cos(yaw), np.sin(yaw)
        v = v @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]], dtype=np.float32)
    return Mesh((v + np.asarray(position, dtype=np.float32)).astype(np.float32), t)


def box(size, base_center, yaw: float = 0.0) -> Mesh:
    """A box of ``size`` (x, y, z) whose bottom face is centred at ``base_center``."""
    return _place("box", size, base_center, yaw)


def cylinder(radius: float, height: float, base_center, resolution: int = 10) -> Mesh:
    """An upright cylinder standing on ``base_center``."""
    return _place("cylinder", (radius, radius, height), base_center, 0.0, resolution)


def ellipsoid(radii, center, yaw: float = 0.0, resolution: int = 8) -> Mesh:
    """An ellipsoid with semi-axes ``radii`` centred at ``center``."""
    return _place("sphere", radii, center, yaw, resolution)


def cone(radius: float, height: float, base_center, resolution: int = 10) -> Mesh:
    """An upright cone standing on ``base_center``."""
    return _place("cone", (radius, radius, height), base_center, 0.0, resolution)


def wheel(radius: float, width: float, center, yaw: float = 0.0) -> Mesh:
    """A cylinder lying on its side (axis across the vehicle), centred at ``center``."""
    v, t = _unit("cylinder", 10)
    v = (v - np.float32([0, 0, 0.5])) * np.float32([radius, radius, width])
    v = v[:, [0, 2, 1]]  # axis z -> y
    c, s = np.cos(yaw), np.sin(yaw)
    v = v @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]], dtype=np.float32)
    return Mesh((v + np.asarray(center, dtype=np.float32)).astype(np.float32), t[:, [0, 2, 1]])


def height_field(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> Mesh:
    """A grid mesh over ``x`` (nx,) by ``y`` (ny,) with heights ``z`` (nx, ny)."""
    nx, ny = len(x), len(y)
    gx, gy = np.meshgrid(x, y, indexing="ij")
    vertices = np.stack([gx, gy, z], axis=-1).reshape(-1, 3).astype(np.float32)
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    a = (i * ny + j).ravel()
    b, c, d = a + ny, a + 1, a + ny + 1
    triangles = np.concatenate([np.stack([a, b, c], 1), np.stack([c, b, d], 1)])
    return Mesh(vertices, triangles.astype(np.uint32))
