"""``pcal simulate``: labelled scans of a domain, written in its dataset's native format.

Every scan has its own random generator, seeded from (seed, sensor, sequence, scan), so the same
arguments give byte-identical files on one machine whatever the number of workers (another
CPU may round a float32 coordinate differently in its last bit; labels stay identical).
A run records its arguments in ``OUT/simulate.json`` first; run again with the same
arguments, it keeps the scans already written (each scan's label file is written last) and
makes the rest.
"""

from __future__ import annotations

import hashlib
import json
import zlib
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from pcal.datasets import kitti, nuscenes
from pcal.datasets.classmaps import RAW_CLASSES
from pcal.errors import OptionError, check_seed
from pcal.fileio import atomic_write_text, exclusive, read_text
from pcal.sim.classes import NO_POINT, SIM_CLASSES, raw_id
from pcal.sim.domains import Domain, get_domain
from pcal.sim.lidar import SimScan, cast
from pcal.sim.scene import Part, build_scene, make_street

STATE_NAME = "simulate.json"
_RAW_BINS = 260  # raw ids of every dataset are < 260
_TIME0 = 1_700_000_000_000_000  # microseconds; nuScenes timestamps of simulated keyframes


@dataclass(frozen=True)
class Job:
    """One scan to make: its sequence and number."""

    sequence: str
    index: int


@dataclass
class SimulationSummary:
    """What a simulation wrote."""

    out: Path
    sensor: str
    dataset: str
    scans: dict[str, int] = field(default_factory=dict)
    raw_counts: np.ndarray = field(default_factory=lambda: np.zeros(_RAW_BINS, np.int64))
    resumed: int = 0

    @property
    def points(self) -> int:
        """Points written, all scans."""
        return int(self.raw_counts.sum())

    def class_counts(self) -> dict[str, int]:
        """Points per raw class name of the dataset (classes with points only)."""
        names = RAW_CLASSES[self.dataset]
        return {f"{i} {names[i]}": int(c) for i, c in enumerate(self.raw_counts) if c}

    def to_dict(self) -> dict:
        """Plain data for JSON: what was made (the same however many runs made it)."""
        return {"sensor": self.sensor, "dataset": self.dataset, "scans": self.scans,
                "points": self.points, "class_counts": self.class_counts()}


def rng_for(*keys: int | str) -> np.random.Generator:
    """The generator of (seed, sensor, sequence[, scan]): strings enter by their CRC32."""
    return np.random.default_rng([k if isinstance(k, int) else zlib.crc32(k.encode())
                                  for k in keys])


def simulate_scan(domain: Domain, seed: int, sequence: str, index: int,
                  range_max: float | None = None) -> tuple[SimScan, list[Part]]:
    """Build one scan's scene and ray cast it; returns the scan and the scene's parts."""
    sensor = domain.sensor if range_max is None else replace(domain.sensor, range_max=range_max)
    street = make_street(rng_for(seed, domain.name, sequence), domain.stats)
    rng = rng_for(seed, domain.name, sequence, index)
    parts = build_scene(street, rng, domain.stats, extent=sensor.range_max)
    return cast(parts, sensor, (0.0, street.sensor_y, sensor.height), rng), parts


def native_labels(dataset: str, scan: SimScan, parts: list[Part]) -> np.ndarray:
    """Raw ids of ``dataset`` per point (NO_POINT where the dataset records no point)."""
    per_part = np.array([raw_id(dataset, SIM_CLASSES[p.code], p.instance, p.moving)
                         for p in parts], dtype=np.int64)
    return per_part[scan.part]


def _token(seed: int, sensor: str, sequence: str, index: int) -> str:
    return hashlib.md5(f"pcal-sim/{seed}/{sensor}/{sequence}/{index}".encode()).hexdigest()


def _nuscenes_files(seed: int, sensor: str, job: Job) -> tuple[str, str, int]:
    timestamp = _TIME0 + zlib.crc32(job.sequence.encode()) % 100_000 * 10**6 + job.index * 500_000
    return f"pcal-sim-{job.sequence}__LIDAR_TOP__{timestamp}", \
        _token(seed, sensor, job.sequence, job.index), timestamp


def _label_file(out: Path, domain: Domain, seed: int, job: Job) -> Path:
    if domain.dataset == "nuscenes":
        _, token, _ = _nuscenes_files(seed, domain.name, job)
        return out / "lidarseg" / "v1.0-trainval" / f"{token}_lidarseg.bin"
    return kitti.label_path(out, job.sequence, job.index)


def _write(out: Path, domain: Domain, seed: int, job: Job, scan: SimScan,
           raw: np.ndarray) -> None:
    keep = raw != NO_POINT
    xyz, intensity, raw = scan.xyz[keep], scan.intensity[keep], raw[keep]
    if domain.dataset == "nuscenes":
        name, token, _ = _nuscenes_files(seed, domain.name, job)
        points = np.column_stack([xyz, np.round(intensity * 255), scan.beam[keep]])
        nuscenes.write_sample(out, name, token, points, raw.astype(np.uint8))
        return
    labels = raw.astype(np.uint32)
    if domain.dataset in ("semantickitti", "semanticposs"):  # these carry instance ids
        labels |= scan.instance[keep].astype(np.uint32) << 16
    kitti.write_scan(out, job.sequence, job.index, np.column_stack([xyz, intensity]), labels)


def run_job(args: tuple[Path, str, int, float | None, Job]) -> tuple[np.ndarray, bool]:
    """Make (or, where its label file exists, count) one scan.

    Returns its raw-id histogram and whether an earlier run had made it.
    """
    out, sensor, seed, range_max, job = args
    domain = get_domain(sensor)
    label_file = _label_file(out, domain, seed, job)
    if label_file.is_file():  # written by an earlier, interrupted run
        if domain.dataset == "nuscenes":
            raw = np.fromfile(label_file, np.uint8)
        else:  # the low 16 bits: the semantic id (the high ones carry the instance)
            raw = np.fromfile(label_file, np.uint32) & 0xFFFF
        return np.bincount(raw, minlength=_RAW_BINS), True
    scan, parts = simulate_scan(domain, seed, job.sequence, job.index, range_max)
    raw = native_labels(domain.dataset, scan, parts)
    _write(out, domain, seed, job, scan, raw)
    return np.bincount(raw[raw != NO_POINT], minlength=_RAW_BINS), False


def plan_jobs(domain: Domain, scans: int, sequences: int) -> list[Job]:
    """Spread ``scans`` over ``sequences`` sequences (the first ones take the remainder)."""
    if scans < 1:
        raise OptionError("--scans", f"must be at least 1, got {scans}")
    names = domain.sequence_names(sequences)
    if scans < len(names):
        raise OptionError("--scans", f"{scans} scans cannot fill {len(names)} sequences")
    per, extra = divmod(scans, len(names))
    return [Job(name, i) for k, name in enumerate(names) for i in range(per + (k < extra))]


def _check_state(out: Path, state: dict) -> None:
    path = out / STATE_NAME
    if path.is_file():
        try:
            earlier = json.loads(read_text(path))["arguments"]
        except (json.JSONDecodeError, KeyError, TypeError):
            raise OptionError(path, "unreadable state of an earlier simulation") from None
        if earlier != state:
            raise OptionError(out, f"holds a simulation made with other arguments ({earlier})")
    elif out.is_dir() and any(out.iterdir()):
        raise OptionError(out, "is not empty and holds no pcal simulation; choose another OUT")


#: The longest range a simulated sensor may have (metres; the scene grows with it).
MAX_RANGE = 250.0


def simulate(out: str | Path, sensor: str, scans: int, sequences: int = 1, seed: int = 0,
             range_max: float | None = None, workers: int = 1,
             on_scan: Callable[[], None] | None = None) -> SimulationSummary:
    """Simulate ``scans`` scans of ``sensor`` into ``out`` (resuming an interrupted run)."""
    out = Path(out)
    domain = get_domain(sensor)
    check_seed(seed)
    if range_max is not None and not domain.sensor.range_min < range_max <= MAX_RANGE:
        raise OptionError("--range-max", f"must exceed the sensor's minimum range "
                                         f"{domain.sensor.range_min} m and be at most "
                                         f"{MAX_RANGE:g} m, got {range_max}")
    jobs = plan_jobs(domain, scans, sequences)
    state = {"sensor": sensor, "scans": scans, "sequences": sequences, "seed": seed,
             "range_max": range_max}
    with exclusive(out):  # one simulation into OUT at a time
        _check_state(out, state)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / STATE_NAME, json.dumps({"arguments": state}, indent=2))
        summary = SimulationSummary(out=out, sensor=sensor, dataset=domain.dataset)
        tasks = [(out, sensor, seed, range_max, job) for job in jobs]
        with ProcessPoolExecutor(workers) if workers > 1 else _InProcess() as pool:
            for job, (counts, resumed) in zip(jobs, pool.map(run_job, tasks)):
                summary.resumed += resumed
                summary.raw_counts += counts
                summary.scans[job.sequence] = summary.scans.get(job.sequence, 0) + 1
                if on_scan is not None:
                    on_scan()
        if domain.dataset == "nuscenes":
            _write_tables(out, domain, seed, jobs)
        atomic_write_text(out / STATE_NAME, json.dumps(
            {"arguments": state, "summary": summary.to_dict()}, indent=2))
        return summary


def _write_tables(out: Path, domain: Domain, seed: int, jobs: list[Job]) -> None:
    records = []
    for job in jobs:
        name, token, timestamp = _nuscenes_files(seed, domain.name, job)
        records.append((token, out / "samples" / "LIDAR_TOP" / f"{name}.pcd.bin",
                        _label_file(out, domain, seed, job), job.sequence, timestamp))
    nuscenes.write_tables(out, records)


class _InProcess:
    """A stand-in for a process pool that maps in this process (for one worker)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        return None

    @staticmethod
    def map(fn, items):
        return map(fn, items)
