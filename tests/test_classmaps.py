"""Class maps against the spec tables, and user maps in YAML."""

import re

import numpy as np
import pytest
import yaml

from pcal.datasets.classmaps import (
    RAW_CLASSES,
    TASKS,
    ClassMap,
    class_map_from_dict,
    get_task,
    kitti_rgb,
    load_class_map,
)
from pcal.errors import BadFileError, OptionError
from tests.helpers import parse_spec_tables


def test_every_raw_id_of_every_spec_table(spec):
    tables = parse_spec_tables(spec.read_text())
    assert set(tables) == set(TASKS)
    for task, by_format in tables.items():
        cm = TASKS[task]
        names = by_format.pop("names")
        assert list(cm.classes) == [names[i] for i in sorted(names)], task
        assert set(by_format) == {cm.source_format, cm.target_format}
        for side in ("source", "target"):
            fmt = cm.format_of(side)
            expected = {raw: cid for cid, raws in by_format[fmt].items() for raw in raws}
            lut = cm.lookup_table(side)
            for raw in RAW_CLASSES[fmt]:  # every raw id: its class or 0 (ignored)
                assert lut[raw] == expected.get(raw, 0), (task, side, raw)


def test_known_entries_without_the_spec():
    assert TASKS["syn2kitti"].num_classes == 19
    assert TASKS["syn2poss"].num_classes == 13
    kitti = TASKS["syn2kitti"].lookup_table("target")
    assert kitti[[10, 252, 60, 52, 99, 1]].tolist() == [1, 1, 9, 0, 0, 0]
    poss = TASKS["syn2poss"].lookup_table("source")
    assert poss[[8, 9, 22, 25]].tolist() == [5, 0, 0, 13]
    nus = TASKS["kitti2nus"].lookup_table("target")
    assert nus[[2, 5, 17, 20, 31]].tolist() == [2, 0, 1, 1, 0]
    assert TASKS["nus2kitti"].source_format == "nuscenes"


def test_colours_follow_semantickitti():
    cm = TASKS["syn2kitti"]
    assert cm.colors[cm.classes.index("car")] == (100, 150, 245)
    assert cm.colors[cm.classes.index("road")] == (255, 0, 255)
    assert cm.colors[cm.classes.index("vegetation")] == (0, 175, 0)
    assert kitti_rgb(10) == (100, 150, 245)


def test_inverse_map_gives_a_raw_id_of_each_class():
    cm = TASKS["syn2kitti"]
    inv = cm.inverse("target")
    lut = cm.lookup_table("target")
    assert inv[0] == 0 and inv[1] == 10
    assert all(lut[raw] == unified for unified, raw in inv.items())


def test_lookup_is_vectorized_over_uint32_semantics():
    lut = TASKS["syn2kitti"].lookup_table("target")
    raw = np.array([10, 40, 70, 9999], dtype=np.uint32)
    assert lut[raw].tolist() == [1, 9, 15, 0]


@pytest.mark.parametrize("task", sorted(TASKS))
def test_user_map_yaml_round_trip(tmp_path, task):
    path = tmp_path / "map.yaml"
    path.write_text(yaml.safe_dump(TASKS[task].to_dict()))
    assert load_class_map(path) == TASKS[task]


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.pop("classes"), "missing key 'classes'"),
    (lambda d: d.update(source_format="kitti"), "source_format 'kitti'"),
    (lambda d: d["classes"][0].update(target=[9999]), "defines no raw id 9999"),
    (lambda d: d["classes"][1].update(target=[10]), "mapped to two classes"),
    (lambda d: d["classes"][0].update(color=[1, 2]), "color must be three integers"),
    (lambda d: d["classes"][0].update(id=5), "has id 5, expected 1"),
])
def test_invalid_user_maps_are_refused(tmp_path, mutate, message):
    data = TASKS["syn2kitti"].to_dict()
    mutate(data)
    with pytest.raises(OptionError, match=re.escape(message)):
        class_map_from_dict(data, tmp_path / "m.yaml")


def test_unreadable_map_names_the_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("classes: [unclosed")
    with pytest.raises(OptionError, match=r"bad.yaml: invalid class map: not valid YAML"):
        load_class_map(bad)
    with pytest.raises(BadFileError, match=r"missing.yaml: cannot read"):
        load_class_map(tmp_path / "missing.yaml")
    (tmp_path / "latin1.yaml").write_bytes("task: caf\xe9".encode("latin-1"))
    with pytest.raises(BadFileError, match=r"latin1.yaml: not UTF-8 text \(byte 0xe9 at offset 9"):
        load_class_map(tmp_path / "latin1.yaml")


def test_unknown_task():
    with pytest.raises(OptionError, match="unknown task 'x'"):
        get_task("x")


def test_class_map_is_plain_data():
    cm = TASKS["kitti2nus"]
    assert isinstance(cm, ClassMap)
    assert cm.raw_map("source")[252] == 1
