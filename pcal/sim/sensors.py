"""Spinning LiDAR sensor models: beam geometry, range noise, dropout and intensity."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Sensor:
    """A spinning LiDAR.

    ``elevations`` are the beams' angles in degrees, top beam first. Rays go beam by beam, each
    beam sweeping ``columns`` azimuths counter-clockwise from straight ahead (as SemanticKITTI's
    scans are ordered).
    """

    name: str
    elevations: tuple[float, ...]
    columns: int
    height: float
    range_min: float = 2.0
    range_max: float = 80.0
    range_noise: float = 0.02
    dropout: float = 0.0
    intensity_model: str = "physical"  # or "simple": the material's reflectivity alone
    intensity_noise: float = 0.0

    @property
    def beams(self) -> int:
        """Number of beams."""
        return len(self.elevations)

    def ray_directions(self) -> np.ndarray:
        """Unit ray directions, float32 (beams * columns, 3), beam-major."""
        elevation = np.radians(np.asarray(self.elevations, dtype=np.float64))[:, None]
        azimuth = 2 * np.pi * np.arange(self.columns) / self.columns
        azimuth = np.where(azimuth > np.pi, azimuth - 2 * np.pi, azimuth)[None, :]
        cos_el = np.cos(elevation)
        directions = np.stack(np.broadcast_arrays(cos_el * np.cos(azimuth),
                                                  cos_el * np.sin(azimuth),
                                                  np.sin(elevation)), axis=-1)
        return directions.reshape(-1, 3).astype(np.float32)

    def intensity(self, reflectivity: np.ndarray, cos_incidence: np.ndarray,
                  ranges: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Return intensity in [0, 1] from material, incidence angle and range."""
        if self.intensity_model == "simple":
            return reflectivity.astype(np.float32)
        value = reflectivity * (0.35 + 0.65 * np.abs(cos_incidence)) * np.exp(-ranges / 150.0)
        value = value + rng.normal(0.0, self.intensity_noise, size=value.shape)
        return np.clip(value, 0.0, 1.0).astype(np.float32)


def _hdl64e() -> tuple[float, ...]:
    """The HDL-64E's two blocks of 32 lasers: about +2 to -8.3 and -8.8 to -24.9 degrees."""
    return tuple(np.concatenate([np.linspace(2.0, -8.33, 32),
                                 np.linspace(-8.83, -24.9, 32)]).round(3).tolist())


def _pandora40() -> tuple[float, ...]:
    """A 40-line sensor, denser near the horizon (+7 to -16 degrees)."""
    return tuple(np.concatenate([np.linspace(7.0, 2.0, 6), np.linspace(1.67, -6.0, 24),
                                 np.linspace(-7.0, -16.0, 10)]).round(3).tolist())


SENSORS: dict[str, Sensor] = {
    "kitti64": Sensor("kitti64", _hdl64e(), 2048, 1.73, range_max=80.0, range_noise=0.02,
                      dropout=0.03, intensity_noise=0.03),
    "nuscenes32": Sensor("nuscenes32", tuple(np.linspace(10.67, -30.67, 32).round(3).tolist()),
                         1090, 1.84, range_min=1.0, range_max=70.0, range_noise=0.03,
                         dropout=0.02, intensity_noise=0.05),
    "synthetic": Sensor("synthetic", tuple(np.linspace(3.0, -25.0, 64).round(3).tolist()),
                        1800, 1.73, range_max=80.0, range_noise=0.0, dropout=0.0,
                        intensity_model="simple"),
    "poss40": Sensor("poss40", _pandora40(), 1800, 1.6, range_max=60.0, range_noise=0.03,
                     dropout=0.04, intensity_noise=0.04),
}
