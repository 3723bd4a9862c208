"""``pcal convert``: native datasets -> the unified layout (KITTI layout + ``pcal.yaml``).

Conversion plans every scan first and checks every file's size and pairing before it writes
anything. It writes into a staging folder beside ``out`` (each file atomically), writes the
manifest last, and renames the folder into place, so a failed or killed run never leaves a
dataset that looks complete.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import zlib
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from pcal.datasets import kitti, nuscenes
from pcal.datasets.binfiles import record_count
from pcal.datasets.classmaps import ClassMap, check_side
from pcal.datasets.formats import VAL_SHARE, NativeFormat
from pcal.datasets.manifest import Manifest, write_manifest
from pcal.datasets.pointfile import oddities
from pcal.datasets.scan import check_label_count, check_points
from pcal.errors import BadFileError, OptionError, check_seed, warn
from pcal.fileio import atomic_write_text, exclusive_beside, hard_link, read_text

SUMMARY_NAME = "conversion.json"

# Readers per layout: (points reader, labels reader, float32 columns, label dtype).
_LAYOUTS = {
    "kitti": (kitti.read_points, kitti.read_labels, kitti.POINT_COLUMNS, np.uint32),
    "nuscenes": (nuscenes.read_points, nuscenes.read_lidarseg, nuscenes.POINT_COLUMNS, np.uint8),
}


@dataclass(frozen=True)
class PlannedScan:
    """One native scan and where it goes: output sequence, scan number and split."""

    scan: Path
    label: Path
    sequence: str
    index: int
    split: str


@dataclass(frozen=True)
class _Group:
    """Native scans of one output sequence: (scan, label, index) and a split if one is fixed."""

    sequence: str
    items: list[tuple[Path, Path, int]]
    split: str | None = None


@dataclass
class ConversionSummary:
    """What a conversion did; ``class_counts`` maps split -> counts of ids 0..C."""

    out: Path
    class_names: list[str]
    scans: Counter = field(default_factory=Counter)
    class_counts: dict[str, np.ndarray] = field(default_factory=dict)
    unknown_ids: Counter = field(default_factory=Counter)
    skipped: list[tuple[str, str]] = field(default_factory=list)
    intensity_clipped: int = 0
    linked_scans: int = 0
    bytes_read: int = 0
    seconds: float = 0.0
    #: kind of :func:`~pcal.datasets.pointfile.oddities` -> (scans, the first, its message)
    odd_scans: dict[str, tuple[int, Path, str]] = field(default_factory=dict)

    @property
    def points(self) -> int:
        """Points converted, all splits."""
        return int(sum(c.sum() for c in self.class_counts.values()))

    def point_counts(self) -> dict[str, dict[str, int]]:
        """split -> class name (and 'ignored') -> points."""
        names = ["ignored", *self.class_names]
        return {split: {n: int(c) for n, c in zip(names, counts)}
                for split, counts in self.class_counts.items()}

    def to_dict(self) -> dict:
        """Plain data for JSON."""
        return {
            "out": str(self.out), "scans": dict(self.scans), "points": self.points,
            "point_counts": self.point_counts(),
            "unknown_ids": {int(k): int(v) for k, v in sorted(self.unknown_ids.items())},
            "skipped": [{"path": p, "why": w} for p, w in self.skipped],
            "intensity_clipped": self.intensity_clipped, "linked_scans": self.linked_scans,
            "odd_scans": {kind: {"scans": n, "first": str(path), "why": why}
                          for kind, (n, path, why) in self.odd_scans.items()},
            "bytes_read": self.bytes_read, "seconds": round(self.seconds, 3),
        }


# ---------------------------------------------------------------- planning


def _kitti_groups(src: Path, skipped: list) -> list[_Group]:
    groups = []
    for sequence in kitti.list_sequences(src):
        scans = kitti.list_scans(src, sequence)
        named = [s for s in scans if s.stem.isdigit()]
        skipped += [(str(s), "scan name is not NNNNNN.bin") for s in scans if not s.stem.isdigit()]
        if not named:
            skipped.append((str(kitti.sequences_dir(src) / sequence), "no velodyne/*.bin scans"))
            continue
        labels = [kitti.find_label(s) for s in named]
        if all(label is None for label in labels):
            skipped.append((str(kitti.sequences_dir(src) / sequence),
                            "no label files (an unlabelled test sequence)"))
            continue
        for scan, label in zip(named, labels):
            if label is None:
                raise BadFileError(scan.parent.parent / "labels" / f"{scan.stem}.label",
                                   f"missing label file for scan {scan}")
        groups.append(_Group(sequence, [(s, lab, int(s.stem)) for s, lab in zip(named, labels)]))
    return groups


def _nuscenes_groups(src: Path, pairs: Path | None, skipped: list) -> list[_Group]:
    versions = nuscenes.table_versions(src)
    if pairs is not None:
        return [_Group("00", [(s.scan, s.label, i)
                              for i, s in enumerate(nuscenes.samples_from_pairs(src, pairs))])]
    if not versions:
        raise BadFileError(src, "no nuScenes tables (<version>/sample_data.json and "
                                "lidarseg.json); pass --pairs FILE.csv of scan_path,label_path")
    groups: dict[tuple[str, str | None], list] = {}
    used = set()
    for version_dir in versions:
        for s in nuscenes.samples_from_tables(src, version_dir):
            split = None if s.scene is None else nuscenes.official_split(s.scene, version_dir.name)
            groups.setdefault((s.scene or "00", split), []).append((s.scan, s.label))
            used.add(s.scan)
    lidar_dir = src / "samples" / "LIDAR_TOP"
    skipped += [(str(p), "no lidarseg record") for p in sorted(lidar_dir.glob("*.pcd.bin"))
                if p not in used]
    return [_Group(seq, [(scan, label, i) for i, (scan, label) in enumerate(items)], split)
            for (seq, split), items in sorted(groups.items(), key=lambda kv: kv[0][0])]


def _seeded_val(sequence: str, n: int, seed: int) -> set[int]:
    """Positions of the seeded VAL_SHARE of a sequence's n scans that become val.

    A sequence of two or more scans gives at least one, so small samples have a val split.
    """
    size = max(1, round(VAL_SHARE * n)) if n >= 2 else 0
    rng = np.random.default_rng([seed, zlib.crc32(sequence.encode())])
    return set(rng.choice(n, size=size, replace=False).tolist())


def _assign_splits(groups: list[_Group], fmt: NativeFormat, seed: int) -> list[PlannedScan]:
    planned = []
    for g in groups:
        if g.split is not None or fmt.train is not None:
            split = g.split or fmt.split_of(g.sequence)
            planned += [PlannedScan(s, lab, g.sequence, i, split) for s, lab, i in g.items]
            continue
        val = _seeded_val(g.sequence, len(g.items), seed)
        for pos, (s, lab, i) in enumerate(g.items):
            is_val = pos in val
            planned.append(PlannedScan(s, lab, f"{g.sequence}-val" if is_val else g.sequence, i,
                                       "val" if is_val else "train"))
    return planned


def plan_conversion(src: Path, fmt: NativeFormat, sequences: list[str] | None = None,
                    pairs: Path | None = None, seed: int = 0
                    ) -> tuple[list[PlannedScan], list[tuple[str, str]]]:
    """Every scan to convert, with its output place and split, and the files skipped and why."""
    skipped: list[tuple[str, str]] = []
    if fmt.layout == "kitti":
        if pairs is not None:
            raise OptionError("--pairs", f"pairing files are for nuscenes, not {fmt.name}")
        groups = _kitti_groups(src, skipped)
    else:
        groups = _nuscenes_groups(src, pairs, skipped)
    if sequences is not None:
        missing = sorted(set(sequences) - {g.sequence for g in groups})
        if missing:
            raise OptionError("--sequences", f"{src} has no labelled sequence {missing[0]!r}")
        groups = [g for g in groups if g.sequence in sequences]
    planned = _assign_splits(groups, fmt, seed)
    if not planned:
        where = "sequences/SS/velodyne/*.bin" if fmt.layout == "kitti" else "samples/LIDAR_TOP"
        raise BadFileError(src, f"no labelled scans found (looked for {where})")
    return planned, skipped


def check_sizes(planned: list[PlannedScan], fmt: NativeFormat) -> int:
    """Check every scan's record size, emptiness and label count from file sizes alone.

    Returns the total bytes the conversion will read.
    """
    _, _, columns, label_dtype = _LAYOUTS[fmt.layout]
    total = 0
    for p in planned:
        n = record_count(p.scan, np.float32, columns)
        if n == 0:
            raise BadFileError(p.scan, "empty scan (0 points)")
        check_label_count(p.label, record_count(p.label, label_dtype), n)
        total += n * (4 * columns + np.dtype(label_dtype).itemsize)
    return total


# ---------------------------------------------------------------- converting


@dataclass(frozen=True)
class _ScanResult:
    split: str
    class_counts: np.ndarray
    unknown_ids: dict[int, int]
    intensity_clipped: int
    bytes_read: int
    scan: Path
    linked: bool = False
    oddities: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class _ScanConverter:
    """Converts one planned scan into ``out``; the same for every scan of a run."""

    out: Path
    fmt: NativeFormat
    lut: np.ndarray
    defined: np.ndarray
    num_classes: int
    clip_intensity: bool = True
    link: bool = True

    def _link_unchanged(self, p: PlannedScan, native: np.ndarray, points: np.ndarray) -> bool:
        """Hard-link the converted points to the source where they are its very bytes (a
        float32 x, y, z, intensity ``.bin`` whose intensities need no scaling or clipping);
        False where they are not, or the file system cannot link."""
        unchanged = (native.dtype == np.float32 and native.shape[1] == kitti.POINT_COLUMNS
                     and p.scan.stat().st_size == points.nbytes
                     and np.array_equal(native[:, 3], points[:, 3]))
        target = kitti.scan_path(self.out, p.sequence, p.index)
        return self.link and unchanged and hard_link(p.scan, target)

    def __call__(self, p: PlannedScan) -> _ScanResult:
        read_points, read_labels, _, _ = _LAYOUTS[self.fmt.layout]
        native = read_points(p.scan)
        check_points(p.scan, native[:, :4])
        points = np.empty((len(native), 4), dtype=np.float32)
        points[:, :3] = native[:, :3]
        intensity = native[:, 3] * np.float32(self.fmt.intensity_scale)
        clipped = 0
        points[:, 3] = intensity
        if self.clip_intensity:
            clipped = int(np.count_nonzero((intensity < 0) | (intensity > 1)))
            np.clip(intensity, 0, 1, out=points[:, 3])
        raw = np.asarray(read_labels(p.label))
        sem = raw & kitti.SEMANTIC_MASK if raw.dtype == np.uint32 else raw
        unified = self.lut[sem]
        undefined = ~self.defined[sem]
        unknown = {}
        if undefined.any():
            ids, counts = np.unique(sem[undefined], return_counts=True)
            unknown = dict(zip(ids.tolist(), counts.tolist()))
        labels = unified.astype(np.uint32)
        if raw.dtype == np.uint32:
            labels |= raw & ~np.uint32(kitti.SEMANTIC_MASK)  # keep instance ids
        kitti.write_labels(kitti.label_path(self.out, p.sequence, p.index), labels)
        linked = self._link_unchanged(p, native, points)
        if not linked:
            kitti.write_points(kitti.scan_path(self.out, p.sequence, p.index), points)
        return _ScanResult(
            split=p.split,
            class_counts=np.bincount(unified, minlength=self.num_classes + 1),
            unknown_ids=unknown,
            intensity_clipped=clipped,
            bytes_read=native.nbytes + raw.nbytes,
            scan=p.scan,
            linked=linked,
            oddities=oddities(native[:, :3], native[:, 3]),
        )


def _resolve_side(class_map: ClassMap, fmt: NativeFormat, side: str | None) -> str:
    if side is not None:
        check_side(side)
        if class_map.format_of(side) != fmt.name:
            raise OptionError("--side", f"the {side} side of task {class_map.task} is "
                                        f"{class_map.format_of(side)}, not {fmt.name}")
        return side
    sides = [s for s in ("source", "target") if class_map.format_of(s) == fmt.name]
    if not sides:
        raise OptionError("--task", f"task {class_map.task} maps {class_map.source_format} and "
                                    f"{class_map.target_format}, not {fmt.name}")
    if len(sides) == 2:
        raise OptionError("--side", f"both sides of task {class_map.task} are {fmt.name}: "
                                    "say --side source or --side target")
    return sides[0]


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise OptionError(out, "exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not (out / "pcal.yaml").is_file():
            raise OptionError(out, "is not empty and is not a pcal dataset; choose another OUT")
        if not overwrite:
            raise OptionError(out, "already holds a converted dataset (pass --overwrite to "
                                   "replace it)")


def _check_finished_simulation(src: Path) -> None:
    """Refuse a folder that ``pcal simulate`` is still writing (or was stopped in): its
    ``simulate.json`` gets its summary only at the end."""
    state = src / "simulate.json"
    if state.is_file():
        try:
            finished = "summary" in json.loads(read_text(state))
        except json.JSONDecodeError:
            finished = False
        if not finished:
            raise BadFileError(state, "an unfinished simulation: run the same pcal simulate "
                                      "again to finish it, then convert")


def _recover(out: Path) -> None:
    """Finish a conversion killed between the two renames of :func:`_put_in_place` (OUT moved
    to ``.OUT.old``, the new dataset still in ``.OUT.converting``)."""
    old, staging = out.with_name(f".{out.name}.old"), out.with_name(f".{out.name}.converting")
    if out.exists() or not old.is_dir():
        return
    if (staging / "pcal.yaml").is_file():  # the new dataset was complete: it wins
        os.replace(staging, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(old, out)


def _put_in_place(staging: Path, out: Path) -> None:
    """Rename the finished staging folder to ``out``, replacing an empty or old ``out``."""
    old = None
    if out.is_dir() and any(out.iterdir()):
        old = out.with_name(f".{out.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(out, old)
    elif out.is_dir():
        out.rmdir()
    os.replace(staging, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def convert(src: str | Path, out: str | Path, fmt: str, class_map: ClassMap,
            side: str | None = None, sequences: list[str] | None = None,
            pairs: str | Path | None = None, workers: int = 1, seed: int = 0,
            overwrite: bool = False,
            on_scan: Callable[[int], None] | None = None,
            on_plan: Callable[[int, int], None] | None = None,
            raw_intensity: bool = False, copy: bool = False) -> ConversionSummary:
    """Convert the native dataset at ``src`` into the unified layout at ``out``.

    Intensities are scaled to [0, 1] (nuScenes' 0-255 divided by 255; values outside clipped
    and counted); with ``raw_intensity`` they are kept as the format stores them (the official
    code feeds nuScenes' 0-255 beside KITTI's 0-1 remission). A point file whose bytes need
    no change is a hard link to the source's (no disk used) unless ``copy``.

    ``on_plan(scans, bytes)`` is called once the plan is checked, ``on_scan(bytes)`` after each
    scan. Raises a :class:`~pcal.errors.PcalError` naming the file and the problem; ``out`` is
    then left as it was.
    """
    start = time.perf_counter()
    src, out = Path(src), Path(out)
    check_seed(seed)
    native = class_map.native_format(fmt)
    if raw_intensity:
        native = replace(native, intensity_scale=1.0)
    side = _resolve_side(class_map, native, side)
    if not src.is_dir():
        raise BadFileError(src, "no such folder")
    _check_finished_simulation(src)
    with exclusive_beside(out):  # one conversion into OUT at a time (OUT is swapped whole)
        _recover(out)
        _check_out(out, overwrite)
        planned, skipped = plan_conversion(src, native, sequences,
                                           Path(pairs) if pairs is not None else None, seed)
        total_bytes = check_sizes(planned, native)
        if on_plan is not None:
            on_plan(len(planned), total_bytes)

        defined = np.zeros(1 << 16, dtype=bool)
        defined[list(class_map.raw_classes(native.name))] = True
        staging = out.with_name(f".{out.name}.converting")
        shutil.rmtree(staging, ignore_errors=True)
        converter = _ScanConverter(staging, native, class_map.lookup_table(side), defined,
                                   class_map.num_classes, clip_intensity=not raw_intensity,
                                   link=not copy)
        summary = ConversionSummary(out=out, class_names=list(class_map.classes), skipped=skipped)
        try:
            with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
                for result in pool.map(converter, planned):
                    _add(summary, result)
                    if on_scan is not None:
                        on_scan(result.bytes_read)
            summary.seconds = time.perf_counter() - start
            splits = {split: sorted({p.sequence for p in planned if p.split == split})
                      for split in ("train", "val", "test") if summary.scans[split]}
            atomic_write_text(staging / SUMMARY_NAME, json.dumps(summary.to_dict(), indent=2))
            manifest = _manifest(src, native, class_map, side, splits, summary, seed)
            if raw_intensity:
                manifest.extra["raw_intensity"] = True
            write_manifest(staging, manifest)
            _put_in_place(staging, out)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        _warn_if_mostly_ignored(summary, fmt)
        _warn_of_odd_scans(summary)
        return summary


#: Warn where more than this share of the converted points is ignored (or unknown).
IGNORED_SHARE = 0.5


def _warn_if_mostly_ignored(summary: ConversionSummary, fmt: str) -> None:
    """A conversion that leaves most points ignored: the wrong --format or class map, mostly."""
    points = summary.points
    ignored = sum(int(c[0]) for c in summary.class_counts.values())
    if points and ignored / points > IGNORED_SHARE:
        warn(summary.out, f"{100 * ignored / points:.0f}% of the {points:,} points are ignored "
                          f"or of raw ids {fmt} does not define: is --format {fmt} right?")


def _warn_of_odd_scans(summary: ConversionSummary) -> None:
    """One warning per kind of :func:`~pcal.datasets.pointfile.oddities`, on its first scan."""
    total = sum(summary.scans.values())
    for scans, first, why in summary.odd_scans.values():
        warn(first, f"{why} ({scans:,} of the {total:,} scans alike)")


def _add(summary: ConversionSummary, r: _ScanResult) -> None:
    summary.scans[r.split] += 1
    if r.split in summary.class_counts:
        summary.class_counts[r.split] += r.class_counts
    else:
        summary.class_counts[r.split] = r.class_counts.astype(np.int64)
    summary.unknown_ids.update(r.unknown_ids)
    summary.intensity_clipped += r.intensity_clipped
    summary.linked_scans += r.linked
    summary.bytes_read += r.bytes_read
    for kind, why in r.oddities.items():
        scans, first, first_why = summary.odd_scans.get(kind, (0, r.scan, why))
        summary.odd_scans[kind] = (scans + 1, first, first_why)


def _manifest(src: Path, fmt: NativeFormat, class_map: ClassMap, side: str,
              splits: dict[str, list[str]], summary: ConversionSummary, seed: int) -> Manifest:
    return Manifest(
        dataset=src.resolve().name,
        source_format=fmt.name,
        source_path=str(src.resolve()),
        task=class_map.task,
        side=side,
        classes=[{"id": i, "name": n, "color": list(c)}
                 for i, (n, c) in enumerate(zip(class_map.classes, class_map.colors), start=1)],
        raw_to_unified=dict(sorted(class_map.raw_map(side).items())),
        unified_to_raw=class_map.inverse(side),
        intensity_scale=fmt.intensity_scale,
        splits=splits,
        scan_counts=dict(summary.scans),
        point_counts=summary.point_counts(),
        seed=seed,
    )
