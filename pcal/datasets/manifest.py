"""``pcal.yaml``: the manifest of a converted dataset, written last by ``pcal convert``."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import yaml

from pcal.datasets.classmaps import raw_id_table
from pcal.errors import ManifestError
from pcal.fileio import atomic_write_text, parse_yaml, read_text
from pcal.schema import from_dict

MANIFEST_NAME = "pcal.yaml"
FORMAT_VERSION = 1


@dataclass
class Manifest:
    """What a converted dataset holds and how it was made.

    ``classes`` are the unified classes 1..C as ``{"id", "name", "color"}``; ``point_counts``
    maps split -> class name (and ``"ignored"``) -> points; ``splits`` maps split -> sequences.
    """

    dataset: str
    source_format: str
    source_path: str
    task: str
    side: str
    classes: list[dict]
    raw_to_unified: dict[int, int]
    unified_to_raw: dict[int, int]
    intensity_scale: float
    splits: dict[str, list[str]]
    scan_counts: dict[str, int]
    point_counts: dict[str, dict[str, int]]
    seed: int = 0
    format_version: int = FORMAT_VERSION
    extra: dict = field(default_factory=dict)

    @property
    def class_names(self) -> list[str]:
        """Names of classes 1..C, in id order."""
        return [c["name"] for c in self.classes]

    @property
    def num_classes(self) -> int:
        """C."""
        return len(self.classes)

    @property
    def raw_ids(self) -> np.ndarray:
        """(C + 1,) uint32: unified id -> the source format's raw id (for native export)."""
        return raw_id_table(self.unified_to_raw, self.num_classes)

    def to_yaml(self) -> str:
        """The manifest as YAML text."""
        return yaml.safe_dump(asdict(self), sort_keys=False, default_flow_style=None, width=100)


def manifest_path(root: str | Path) -> Path:
    """``ROOT/pcal.yaml``."""
    return Path(root) / MANIFEST_NAME


def write_manifest(root: str | Path, manifest: Manifest) -> Path:
    """Write ``ROOT/pcal.yaml`` atomically and durably (it marks the dataset complete)."""
    path = manifest_path(root)
    atomic_write_text(path, manifest.to_yaml(), fsync=True)
    return path


def read_manifest(root: str | Path) -> Manifest:
    """Read and check ``ROOT/pcal.yaml``; raises :class:`ManifestError` naming the problem."""
    path = manifest_path(root)
    if not path.is_file():
        raise ManifestError(path, "no such file (not a dataset converted by pcal convert)")
    data = parse_yaml(path, read_text(path), ManifestError)
    if not isinstance(data, dict):
        raise ManifestError(path, "expected a YAML mapping")
    if data.get("format_version") != FORMAT_VERSION:
        raise ManifestError(path, f"format_version {data.get('format_version')!r} is not "
                                  f"{FORMAT_VERSION}")
    manifest = from_dict(Manifest, data, path, "manifest")
    try:
        _check_types(manifest)
    except (TypeError, ValueError, KeyError) as e:
        raise ManifestError(path, f"invalid manifest ({e})") from None
    return manifest


def _check_types(m: Manifest) -> None:
    """What :func:`~pcal.schema.from_dict` cannot see: the classes' keys, ids and colours."""
    if not all(
        isinstance(c, dict) and {"id", "name", "color"} <= set(c) for c in m.classes
    ):
        raise ValueError("classes must be a list of {id, name, color}")
    if [c["id"] for c in m.classes] != list(range(1, len(m.classes) + 1)):
        raise ValueError("class ids must be 1..C in order")
    names = m.class_names
    bad = [n for n in names if not isinstance(n, str) or not n]
    if bad:
        raise ValueError(f"class names must be words, got {bad[0]!r}")
    twice = [n for n in names if names.count(n) > 1]
    if twice:
        raise ValueError(f"class {twice[0]!r} is named twice")
    for split, counts in m.point_counts.items():
        unknown = sorted(set(counts) - {"ignored", *names})
        if unknown:
            raise ValueError(f"point_counts of split {split!r} name a class the dataset does "
                             f"not have ({unknown[0]!r})")
    if not 0 < m.intensity_scale < float("inf"):
        raise ValueError(f"intensity_scale must be a positive number, got {m.intensity_scale}")
    shared = set(m.splits.get("train", [])) & set(m.splits.get("val", []))
    if shared:
        raise ValueError(f"sequence {sorted(shared)[0]} is in both the train and val splits")
    for c in m.classes:
        rgb = c["color"]
        if not (isinstance(rgb, list) and len(rgb) == 3 and
                all(isinstance(v, int) and 0 <= v <= 255 for v in rgb)):
            raise ValueError(f"class {c['name']!r} has colour {rgb!r}, not [r, g, b] in 0..255")
