"""The four simulated domains: a sensor, a kind of street, and a native dataset to write."""

from __future__ import annotations

from dataclasses import dataclass

from pcal.errors import OptionError, lookup
from pcal.sim.scene import SceneStats
from pcal.sim.sensors import SENSORS, Sensor


@dataclass(frozen=True)
class Domain:
    """A simulated domain. ``train`` / ``val`` name the sequences (or nuScenes scenes) it writes
    so that the dataset's own split convention puts them in train and val."""

    name: str
    sensor: Sensor
    dataset: str
    stats: SceneStats
    train: tuple[str, ...]
    val: tuple[str, ...] = ()

    def sequence_names(self, count: int) -> list[str]:
        """``count`` sequence names: one val sequence (where the dataset has a convention)
        once there are two or more, the rest train."""
        if count < 1:
            raise OptionError("--sequences", f"must be at least 1, got {count}")
        n_val = 1 if self.val and count >= 2 else 0
        if count - n_val > len(self.train):
            raise OptionError("--sequences", f"{self.name} writes at most "
                                             f"{len(self.train) + len(self.val[:1])} sequences")
        return list(self.train[:count - n_val]) + list(self.val[:n_val])


def _numbered(*numbers: int) -> tuple[str, ...]:
    return tuple(f"{n:02d}" for n in numbers)


DOMAINS: dict[str, Domain] = {
    "kitti64": Domain(
        "kitti64", SENSORS["kitti64"], "semantickitti", SceneStats(),
        train=_numbered(0, 1, 2, 3, 4, 5, 6, 7, 9, 10), val=_numbered(8)),
    "nuscenes32": Domain(
        "nuscenes32", SENSORS["nuscenes32"], "nuscenes",
        SceneStats(road_width=(8.0, 14.0), building_height=(8.0, 30.0), lane_markings=False,
                   street_closed=0.9, moving_cars=3.0, trucks=0.8, buses=0.4, persons=3.0),
        train=("scene-0001", "scene-0002", "scene-0004", "scene-0005", "scene-0006"),
        val=("scene-0003", "scene-0012")),
    "synthetic": Domain(
        "synthetic", SENSORS["synthetic"], "synlidar",
        SceneStats(catalogue="synthetic", road_width=(8.0, 14.0), building_height=(8.0, 30.0),
                   trees_per_100m=10.0, parked_car_share=0.5, persons=3.0, bicyclists=0.8,
                   motorcyclists=0.4, garbage_cans=0.5, cones=0.5, ego_vehicle=False),
        train=_numbered(*range(13))),
    "poss40": Domain(
        "poss40", SENSORS["poss40"], "semanticposs",
        SceneStats(road_width=(5.0, 9.0), building_height=(4.0, 15.0), lane_markings=False,
                   trees_per_100m=30.0, moving_cars=0.8, trucks=0.0, buses=0.0, persons=6.0,
                   bicyclists=2.0, motorcyclists=0.3, bicycles=3.0, garbage_cans=2.0,
                   cones=1.5),
        train=_numbered(0, 1, 2, 4, 5), val=_numbered(3)),
}


def get_domain(name: str) -> Domain:
    """The domain of sensor ``name``; raises :class:`OptionError` for an unknown one."""
    return lookup(DOMAINS, name, "--sensor", "sensor")
