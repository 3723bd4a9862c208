"""The labelling page's class keys (by the dataset's counts, or a key map file) and its
colours (every class readable against the scene's background)."""

from __future__ import annotations

import re

import pytest
from hypothesis import given
from hypothesis import strategies as st

from pcal.datasets.classmaps import TASKS
from pcal.errors import BadFileError
from pcal.serve import view
from pcal.serve.keys import Key, KeyMap

NAMES = ["car", "bicycle", "road", "sidewalk", "building", "vegetation"]


def test_the_digits_go_to_the_most_frequent_classes_then_shift_digits():
    counts = {"road": 900, "building": 500, "vegetation": 500, "car": 40, "ignored": 9999}
    keys = KeyMap.by_frequency(NAMES, counts)
    assert [keys.label(c) for c in range(1, 7)] == ["4", "5", "1", "6", "2", "3"]
    assert keys.label(0) == "X"  # ignored keeps its key
    many = KeyMap.by_frequency([f"c{i}" for i in range(25)], {})
    assert [many.label(c) for c in (1, 10, 11, 20, 21)] == ["1", "0", "Shift+1", "Shift+0", ""]


def test_a_key_map_file_maps_digits_and_letters(tmp_path):
    path = tmp_path / "keys.yaml"
    path.write_text("1: road\n2: sidewalk\nshift+1: car\nq: vegetation\n")
    keys = KeyMap.load(path, NAMES)
    assert keys.keys[3] == Key("1") and keys.keys[1] == Key("1", shift=True)
    assert [keys.label(c) for c in range(1, 7)] == ["Shift+1", "", "1", "2", "", "Q"]


@pytest.mark.parametrize("text, fragment", [
    ("1: road\n'1': car\n", "key 1 is given twice"),
    ("f: road\n", "key 'f' is not a digit or letter"),
    ("ctrl+1: road\n", "key 'ctrl+1' is not a digit or letter"),
    ("1: lorry\n", "key 1: 'lorry' is not a class of the dataset"),
    ("1: road\n2: road\n", "class 'road' has two keys"),
    ("- road\n", "is not a map of keys to class names"),
    ("1: [road\n", "is not YAML"),
])
def test_a_bad_key_map_file_is_one_error_naming_it(tmp_path, text, fragment):
    path = tmp_path / "keys.yaml"
    path.write_text(text)
    with pytest.raises(BadFileError, match=re.escape(fragment)) as raised:
        KeyMap.load(path, NAMES)
    assert str(path) in str(raised.value) and "\n" not in str(raised.value)
    with pytest.raises(BadFileError, match="cannot be read"):
        KeyMap.load(tmp_path / "missing.yaml", NAMES)


@pytest.mark.parametrize("task", sorted(TASKS))
def test_every_class_colour_of_every_task_reads_against_the_background(task):
    for rgb in TASKS[task].colors:
        shown = view.readable_rgb(rgb)
        assert view.contrast(shown, view.BACKGROUND_RGB) >= view.MIN_CONTRAST, (rgb, shown)
    assert view.contrast(view.SELECTED_RGB, view.BACKGROUND_RGB) >= view.MIN_CONTRAST
    assert view.contrast(view.IGNORED_RGB, view.BACKGROUND_RGB) >= view.MIN_CONTRAST


@given(st.tuples(*[st.integers(0, 255)] * 3))
def test_a_readable_colour_is_the_least_mix_with_white_that_reads(rgb):
    shown = view.readable_rgb(rgb)
    assert view.contrast(shown, view.BACKGROUND_RGB) >= view.MIN_CONTRAST
    if view.contrast(rgb, view.BACKGROUND_RGB) >= view.MIN_CONTRAST:
        assert shown == rgb  # a colour that reads is kept
    assert all(s >= c for s, c in zip(shown, rgb))  # only lightened, towards white
