"""The labelling page's class keys: the unshifted digits for the dataset's most frequent
classes (its converted statistics), Shift + digit for the next ten, or a key map file.

A key map file (``pcal annotate --serve --keys FILE``) is YAML, a key to a class name each
line; keys are digits and letters (``shift+`` before one for Shift), except the page's own
letters; classes it leaves out keep their buttons::

    1: car
    2: road
    shift+1: other-ground
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import yaml

from pcal.errors import BadFileError, os_reason

DIGITS = ("1", "2", "3", "4", "5", "6", "7", "8", "9", "0")
#: The id and key of "ignored" (noise, or no class of the task fits).
IGNORED, IGNORED_KEY = 0, "X"
#: Letters the page's own commands take: ignored, invert, undo, colour, the free / top / side
#: views, hiding the rest of the scan, the selection tool.
PAGE_LETTERS = frozenset("XIZCFTSHB")


@dataclass(frozen=True)
class Key:
    """A key as viser binds it (``hotkey`` and an optional Shift) and as the page shows it."""

    hotkey: str
    shift: bool = False

    @property
    def label(self) -> str:
        return f"Shift+{self.hotkey}" if self.shift else self.hotkey

    @classmethod
    def parse(cls, text: str) -> Key | None:
        """The key ``text`` names (``7``, ``shift+q``), or None where it names none a class
        may take."""
        head, _, tail = str(text).strip().lower().rpartition("+")
        if head not in ("", "shift") or len(tail) != 1 or not tail.isalnum() or \
                not tail.isascii() or tail.upper() in PAGE_LETTERS:
            return None
        return cls(tail.upper(), head == "shift")


@dataclass(frozen=True)
class KeyMap:
    """Which key labels which class: ``keys[class_id]`` (ids 1..C; "ignored" is always X)."""

    keys: Mapping[int, Key]

    def label(self, class_id: int) -> str:
        """The key of ``class_id`` as the page shows it ('' where it has none)."""
        if class_id == IGNORED:
            return IGNORED_KEY
        key = self.keys.get(class_id)
        return key.label if key is not None else ""

    @classmethod
    def by_frequency(cls, class_names: Sequence[str], counts: Mapping[str, int]) -> KeyMap:
        """Digits, then Shift + digits, for the classes from the most points in ``counts``
        (name -> points) to the fewest, ties and classes without counts in id order."""
        order = sorted(range(1, len(class_names) + 1),
                       key=lambda c: (-counts.get(class_names[c - 1], 0), c))
        keys = [Key(d) for d in DIGITS] + [Key(d, shift=True) for d in DIGITS]
        return cls(dict(zip(order, keys)))

    @classmethod
    def load(cls, path: Path, class_names: Sequence[str]) -> KeyMap:
        """The key map file ``path``; raises :class:`BadFileError` naming it and the line's
        problem (a key no class may take, a class the dataset lacks, one class twice)."""
        try:
            data = yaml.safe_load(Path(path).read_text())
        except OSError as e:
            raise BadFileError(path, f"cannot be read ({os_reason(e)})") from None
        except yaml.YAMLError as e:
            raise BadFileError(path, f"is not YAML ({str(e).splitlines()[0]})") from None
        if not isinstance(data, dict) or not data:
            raise BadFileError(path, "is not a map of keys to class names (e.g. '1: car')")
        ids = {name: i for i, name in enumerate(class_names, start=1)}
        keys: dict[int, Key] = {}
        for text, name in data.items():
            key = Key.parse(text)
            if key is None:
                raise BadFileError(path, f"key {text!r} is not a digit or letter (shift+ "
                                         f"before one for Shift), or is one of the page's "
                                         f"own ({', '.join(sorted(PAGE_LETTERS))})")
            if name not in ids:
                raise BadFileError(path, f"key {text!r}: {name!r} is not a class of the "
                                         f"dataset ({', '.join(class_names)})")
            if ids[name] in keys:
                raise BadFileError(path, f"class {name!r} has two keys")
            if key in keys.values():
                raise BadFileError(path, f"key {key.label} is given twice")
            keys[ids[name]] = key
        return cls(keys)
