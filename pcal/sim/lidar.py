"""Ray casting a scene with Open3D's RaycastingScene: points, labels, intensity, beam index."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from pcal.sim.classes import REFLECTIVITY, SIM_CLASSES
from pcal.sim.scene import Part
from pcal.sim.sensors import Sensor

_REFLECTIVITY = np.array([REFLECTIVITY[c] for c in SIM_CLASSES], dtype=np.float32)


@dataclass(frozen=True)
class SimScan:
    """One simulated scan in the sensor frame (the sensor at ``origin`` in the scene); per
    point: the part it hit (index into the scene's parts), its class code, instance and moving
    flag, and the beam."""

    origin: np.ndarray
    xyz: np.ndarray
    part: np.ndarray
    intensity: np.ndarray
    beam: np.ndarray
    code: np.ndarray
    instance: np.ndarray
    moving: np.ndarray


def cast(parts: list[Part], sensor: Sensor, origin: tuple[float, float, float],
         rng: np.random.Generator, nthreads: int = 1) -> SimScan:
    """Ray cast ``parts`` from ``origin`` with ``sensor``; each point is labelled by its part.

    Range noise, dropout and the intensity model are the sensor's; misses, and hits outside
    [range_min, range_max], give no point.
    """
    scene = o3d.t.geometry.RaycastingScene(nthreads=nthreads)
    for part in parts:
        scene.add_triangles(o3d.core.Tensor(part.mesh.vertices),
                            o3d.core.Tensor(part.mesh.triangles))
    directions = sensor.ray_directions()
    rays = np.concatenate([np.broadcast_to(np.float32(origin), directions.shape), directions],
                          axis=1)
    hits = scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays)), nthreads=nthreads)
    t = hits["t_hit"].numpy()
    n = len(t)
    noise = rng.normal(0.0, sensor.range_noise, size=n) if sensor.range_noise else np.zeros(n)
    lost = rng.random(n) < sensor.dropout
    keep = np.isfinite(t) & (t >= sensor.range_min) & (t <= sensor.range_max) & ~lost
    part_of = hits["geometry_ids"].numpy()[keep].astype(np.int64)
    ranges = (t[keep] + noise[keep]).astype(np.float32)
    code = np.array([p.code for p in parts], dtype=np.int64)[part_of]
    cos_incidence = np.einsum("ij,ij->i", hits["primitive_normals"].numpy()[keep],
                              directions[keep])
    return SimScan(
        origin=np.asarray(origin, dtype=np.float32),
        xyz=directions[keep] * ranges[:, None],
        part=part_of,
        intensity=sensor.intensity(_REFLECTIVITY[code], cos_incidence, ranges, rng),
        beam=np.repeat(np.arange(sensor.beams), sensor.columns)[keep],
        code=code,
        instance=np.array([p.instance for p in parts], dtype=np.int64)[part_of],
        moving=np.array([p.moving for p in parts], dtype=bool)[part_of],
    )
