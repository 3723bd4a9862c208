"""The native dataset formats pcal reads: their file layout, intensity scale and split rule.

What differs between SemanticKITTI, SemanticPOSS and SynLiDAR is data in this table, not code.
"""

from __future__ import annotations

from dataclasses import dataclass

from pcal.errors import lookup


@dataclass(frozen=True)
class NativeFormat:
    """One native format.

    ``train`` / ``val`` list the sequences of a fixed split convention; where ``train`` is None the
    format has none, and a seeded share of each sequence's scans becomes val.
    """

    name: str
    layout: str  # "kitti" or "nuscenes"
    intensity_scale: float
    train: tuple[str, ...] | None = None
    val: tuple[str, ...] = ()

    def split_of(self, sequence: str) -> str:
        """The split of a sequence under the fixed convention ('test' where it is in neither)."""
        if self.train is not None and sequence in self.train:
            return "train"
        return "val" if sequence in self.val else "test"


#: Share of each sequence's scans that goes to val where a format has no split convention
#: (at least one scan of a sequence with two or more).
VAL_SHARE = 0.1

FORMATS: dict[str, NativeFormat] = {
    "semantickitti": NativeFormat(
        "semantickitti", "kitti", 1.0,
        train=("00", "01", "02", "03", "04", "05", "06", "07", "09", "10"), val=("08",),
    ),
    "semanticposs": NativeFormat(
        "semanticposs", "kitti", 1.0, train=("00", "01", "02", "04", "05"), val=("03",),
    ),
    "synlidar": NativeFormat("synlidar", "kitti", 1.0),
    "nuscenes": NativeFormat("nuscenes", "nuscenes", 1.0 / 255.0),
}


def get_format(name: str) -> NativeFormat:
    """The native format ``name``; raises :class:`OptionError` for an unknown one."""
    return lookup(FORMATS, name, "--format", "format")
