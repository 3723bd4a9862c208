"""Bad input refused at the door, one line each; nothing written before inputs are known good."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
import yaml

from pcal.datasets import kitti
from pcal.datasets.classmaps import get_task
from pcal.datasets.unified import UnifiedDataset
from pcal.select import rounds
from pcal.select.options import RoundOptions
from pcal.select.store import LabelStore
from pcal.train.checkpoint import LAST, load_checkpoint
from pcal.train.config import TrainConfig
from pcal.train.loop import fit
from tests.helpers import assert_one_line_error, make_kitti, make_nuscenes, small_dataset


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """A converted dataset (2 train scans, 1 val scan), a store with one open round, and a
    checkpoint trained for it."""
    root = tmp_path_factory.mktemp("made")
    data = small_dataset(root, 1_500, sequences=("00", "01", "08"))
    store = LabelStore(root / "store")
    rounds.select_round(UnifiedDataset(data), store, RoundOptions("random"), None)
    fit(TrainConfig.of("target-only", data, str(root / "run"), width=0.25, epochs=1,
                    batch_size=1, voxel_size=0.2, augment=False))
    return data, store.root, root / "run" / LAST


def _copy(made, tmp_path):
    """Copies of the dataset and the store to spoil."""
    data, store, checkpoint = made
    shutil.copytree(data, tmp_path / "u")
    shutil.copytree(store, tmp_path / "s")
    return tmp_path / "u", tmp_path / "s", checkpoint


def _edit_yaml(path, change):
    doc = yaml.safe_load(path.read_text())
    change(doc)
    path.write_text(yaml.safe_dump(doc))


def _edit_json(path, change):
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))


def _native(tmp_path, change):
    """A native SemanticKITTI folder whose first scan ``change`` spoils."""
    src = make_kitti(tmp_path / "src", {"00": 2})
    scan = src / "sequences/00/velodyne/000000.bin"
    points = kitti.read_points(scan).copy()
    change(points)
    kitti.write_points(scan, points)
    return src


def _probs(tmp_path, u, value):
    for scan_id in UnifiedDataset(u).scan_ids("train"):
        n = UnifiedDataset(u).load(scan_id).num_points
        path = tmp_path / "p" / f"{scan_id}.npy"
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, value(n))
    return tmp_path / "p"


def _checkpoint(tmp_path, checkpoint, change):
    ckpt = load_checkpoint(checkpoint)
    change(ckpt)
    torch.save(ckpt, tmp_path / "bad.pt")
    return tmp_path / "bad.pt"


# (name, setup(tmp_path, u, s, ckpt) -> CLI args, fragments of the one line, paths that must
# not exist afterwards)
CASES = [
    ("pcal.yaml not UTF-8",
     lambda t, u, s, c: (u / "pcal.yaml").write_bytes(b"task: caf\xe9\n") and ["info", "--data", u],
     ["pcal.yaml", "not UTF-8"], []),
    ("pcal.yaml colour red",
     lambda t, u, s, c: _edit_yaml(u / "pcal.yaml", lambda d: d["classes"][0].update(
         color="red")) or ["info", "--data", u], ["pcal.yaml", "colour 'red'"], []),
    ("pcal.yaml point counts of the wrong shape",
     lambda t, u, s, c: _edit_yaml(u / "pcal.yaml", lambda d: d.update(point_counts=[1, 2]))
     or ["info", "--data", u], ["pcal.yaml", "'point_counts' is [1, 2]"], []),
    ("store.json not UTF-8",
     lambda t, u, s, c: (s / "store.json").write_bytes(b"\xff{}") and
     ["store-info", "--store", s], ["store.json", "not UTF-8"], []),
    ("store.json without voxel_size",
     lambda t, u, s, c: _edit_json(s / "store.json", lambda d: d.pop("voxel_size")) or
     ["store-info", "--store", s], ["store.json", "missing key 'voxel_size'"], []),
    ("store.json round of the wrong type",
     lambda t, u, s, c: _edit_json(s / "store.json", lambda d: d["rounds"][0].update(
         round="one")) or ["store-info", "--store", s], ["'round' is 'one', not int"], []),
    ("corrupt store record",
     lambda t, u, s, c: (s / "scans/00/000000.npz").write_bytes(b"PK\x03\x04 broken") and
     ["annotate", "--data", u, "--store", s, "--oracle"],
     ["000000.npz", "unreadable label store record"], []),
    ("--map not UTF-8",
     lambda t, u, s, c: (t / "m.yaml").write_bytes(b"task: caf\xe9") and
     ["convert", "--data", make_kitti(t / "src", {"00": 1}), "--out", t / "o", "-f",
      "semantickitti", "--map", t / "m.yaml"], ["m.yaml", "not UTF-8"], ["o"]),
    ("--pairs not UTF-8",
     lambda t, u, s, c: (t / "pairs.csv").write_bytes(b"\xff,\xfe") and
     ["convert", "--data", make_nuscenes(t / "nus", {"scene-0001": 1}, tables=False),
      "--out", t / "o", "-f", "nuscenes", "--task", "nus2kitti", "--pairs", t / "pairs.csv"],
     ["pairs.csv", "not UTF-8"], ["o"]),
    ("nuScenes table not UTF-8",
     lambda t, u, s, c: (make_nuscenes(t / "nus", {"scene-0001": 1}) /
                         "v1.0-trainval/sample_data.json").write_bytes(b"[\xff]") and
     ["convert", "--data", t / "nus", "--out", t / "o", "-f", "nuscenes", "--task",
      "nus2kitti"], ["sample_data.json", "not UTF-8"], ["o"]),
    ("nuScenes table field of the wrong type",
     lambda t, u, s, c: _edit_json(make_nuscenes(t / "nus", {"scene-0001": 1}) /
                                   "v1.0-trainval/sample_data.json",
                                   lambda d: d[0].update(filename=5)) or
     ["convert", "--data", t / "nus", "--out", t / "o", "-f", "nuscenes", "--task",
      "nus2kitti"], ["sample_data.json", "'filename' is 5, not a str"], ["o"]),
    ("a point 100 km away",
     lambda t, u, s, c: ["convert", "--data", _native(t, lambda p: p.__setitem__((3, 0), 1e5)),
                         "--out", t / "o", "-f", "semantickitti", "--task", "syn2kitti"],
     ["000000.bin", "beyond +-1000 m (first at point 3"], ["o"]),
    ("a NaN intensity",
     lambda t, u, s, c: ["convert", "--data", _native(t, lambda p: p.__setitem__((4, 3), np.nan)),
                         "--out", t / "o", "-f", "semantickitti", "--task", "syn2kitti"],
     ["000000.bin", "NaN or inf intensity (first at point 4)"], ["o"]),
    ("a scan file that is a folder",
     lambda t, u, s, c: ["convert", "--data", _folder_for_scan(t), "--out", t / "o", "-f",
                         "semantickitti", "--task", "syn2kitti"],
     ["000001.bin", "is not a file"], ["o"]),
    ("predict a 1e30 m point",
     lambda t, u, s, c: np.save(t / "far.npy", np.full((5, 4), 1e30)) or
     ["predict", t / "far.npy", "--checkpoint", c, "--out", t / "o"],
     ["far.npy", "beyond +-1000 m"], ["o"]),
    ("predict an .npy of strings",
     lambda t, u, s, c: np.save(t / "words.npy", np.array([["a", "b", "c"]])) or
     ["predict", t / "words.npy", "--checkpoint", c, "--out", t / "o"],
     ["words.npy", "expected numbers"], ["o"]),
    ("predict a truncated PLY",
     lambda t, u, s, c: (t / "cut.ply").write_text("ply\nformat ascii 1.0\nelement vertex 2\n"
                                                  "property float x\nproperty float y\n"
                                                  "property float z\nend_header\n1\n") and
     ["predict", t / "cut.ply", "--checkpoint", c, "--out", t / "o"],
     ["cut.ply", "Open3D could not read it (RPly"], ["o"]),
    ("predict a PCD of TYPE B",
     lambda t, u, s, c: (t / "b.pcd").write_text(
         "VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE B B B\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\n"
         "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1\nDATA ascii\n1 2 3\n") and
     ["predict", t / "b.pcd", "--checkpoint", c, "--out", t / "o"],
     ["b.pcd", "Open3D could not read it (Unsupported data type B.)"], ["o"]),
    ("select voxel size 0",
     lambda t, u, s, c: ["select", "--data", u, "--store", t / "new", "--strategy", "random",
                         "--select-voxel-size", "0"],
     ["--select-voxel-size", "must be 0.01 to 100 metres, got 0.0"], ["new"]),
    ("select voxel size NaN",
     lambda t, u, s, c: ["select", "--data", u, "--store", t / "new", "--strategy", "random",
                         "--select-voxel-size", "nan"], ["--select-voxel-size", "got nan"],
     ["new"]),
    ("a label id above C in a converted scan",
     lambda t, u, s, c: kitti.write_labels(u / "sequences/00/labels/000000.label",
                                           np.full(1_500, 99, np.uint32)) or
     ["annotate", "--data", u, "--store", s, "--oracle"],
     ["000000.label", "holds label 99 outside the task's 0..19"], []),
    ("negative probabilities",
     lambda t, u, s, c: ["select", "--data", u, "--store", t / "new", "--strategy", "vcd",
                         "--probs", _probs(t, u, lambda n: -np.ones((n, 19)) / 19)],
     ["000000.npy", "outside [0, 1]"], ["new/scans"]),
    ("probability rows summing to 7",
     lambda t, u, s, c: ["select", "--data", u, "--store", t / "new", "--strategy", "vcd",
                         "--probs", _probs(t, u, lambda n: np.full((n, 19), 7 / 19))],
     ["000000.npy", "row 0 sums to 7"], ["new/scans"]),
    ("annotate --import of a missing folder",
     lambda t, u, s, c: ["annotate", "--data", u, "--store", s, "--import", t / "absent"],
     ["absent", "no such folder"], []),
    ("a folder in place of an imported .label",
     lambda t, u, s, c: (t / "answers/00/000000.label").mkdir(parents=True) or
     ["annotate", "--data", u, "--store", s, "--import", t / "answers"],
     ["000000.label", "is not a file"], []),
    ("--workers 0",
     lambda t, u, s, c: ["convert", "--data", u, "--out", t / "o", "-f", "semantickitti",
                         "--task", "syn2kitti", "--workers", "0"], ["--workers"], ["o"]),
    ("--point-size -2",
     lambda t, u, s, c: ["render-scan", "--data", u, "--scan", "00/000000", "--out",
                         t / "x.png", "--point-size", "-2"],
     ["--point-size", "must be a positive number"], ["x.png"]),
    ("a picture that is not a .png",
     lambda t, u, s, c: ["render-errors", "--data", u, "--scan", "00/000000", "--checkpoint", c,
                         "--out", t / "errors.jpg"], ["--out", "errors.jpg must be a .png file"],
     ["errors.jpg"]),
    ("simulate --range-max nan",
     lambda t, u, s, c: ["simulate", "--out", t / "sim", "--sensor", "kitti64", "--scans", "1",
                         "--range-max", "nan"], ["--range-max"], ["sim"]),
    ("a checkpoint task without class names",
     lambda t, u, s, c: ["evaluate", "--checkpoint", _checkpoint(
         t, c, lambda k: k["task"].pop("class_names")), "--data", u],
     ["bad.pt", "invalid checkpoint task: missing key 'class_names'"], []),
    ("a checkpoint whose weights do not fit its config",
     lambda t, u, s, c: ["evaluate", "--checkpoint", _checkpoint(
         t, c, lambda k: k["config"]["model"].update(width=0.5)), "--data", u],
     ["bad.pt", "its weights do not fit the network"], []),
    ("store.json nested 100000 deep",
     lambda t, u, s, c: (s / "store.json").write_text("[" * 100_000 + "]" * 100_000) and
     ["store-info", "--store", s], ["store.json", "nested too deeply"], []),
    ("pcal.yaml nested 100000 deep",
     lambda t, u, s, c: (u / "pcal.yaml").write_text("[" * 100_000 + "]" * 100_000) and
     ["info", "--data", u], ["pcal.yaml", "nested too deeply"], []),
    ("--map nested 100000 deep",
     lambda t, u, s, c: (t / "m.yaml").write_text("[" * 100_000 + "]" * 100_000) and
     ["convert", "--data", make_kitti(t / "src", {"00": 1}), "--out", t / "o", "-f",
      "semantickitti", "--map", t / "m.yaml"], ["m.yaml", "nested too deeply"], ["o"]),
    ("a YAML alias bomb in pcal.yaml",
     lambda t, u, s, c: (u / "pcal.yaml").write_text(
         "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
             f"{chr(98 + i)}: &{chr(98 + i)} [*{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, "
             f"*{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}]\n" for i in range(9))) and
     ["info", "--data", u, "--json", t / "i.json"], ["pcal.yaml", "aliases"], ["i.json"]),
    ("a class name that is a number",
     lambda t, u, s, c: _edit_yaml(u / "pcal.yaml", lambda d: d["classes"][2].update(name=5))
     or ["info", "--data", u], ["pcal.yaml", "class names must be words, got 5"], []),
    ("two classes of one name in pcal.yaml",
     lambda t, u, s, c: _edit_yaml(u / "pcal.yaml", lambda d: d["classes"][2].update(
         name=d["classes"][1]["name"])) or ["info", "--data", u], ["pcal.yaml", "named twice"],
     []),
    ("an intensity scale of NaN",
     lambda t, u, s, c: _edit_yaml(u / "pcal.yaml", lambda d: d.update(
         intensity_scale=float("nan"))) or ["info", "--data", u],
     ["pcal.yaml", "intensity_scale must be a positive number"], []),
    ("train and val sharing a sequence",
     lambda t, u, s, c: _edit_yaml(u / "pcal.yaml", lambda d: d["splits"].update(
         val=d["splits"]["train"][:1])) or ["info", "--data", u],
     ["pcal.yaml", "in both the train and val splits"], []),
    ("two classes of one name in --map",
     lambda t, u, s, c: _spoiled_map(t, lambda d: d["classes"][2].update(
         name=d["classes"][1]["name"])) and
     ["convert", "--data", make_kitti(t / "src", {"00": 1}), "--out", t / "o", "-f",
      "semantickitti", "--map", t / "m.yaml"], ["m.yaml", "named twice"], ["o"]),
    ("a --map source_format that is a list",
     lambda t, u, s, c: _spoiled_map(t, lambda d: d.update(source_format=["a"])) and
     ["convert", "--data", make_kitti(t / "src", {"00": 1}), "--out", t / "o", "-f",
      "semantickitti", "--map", t / "m.yaml"], ["m.yaml", "source_format must be"], ["o"]),
    ("predict an .npy with a broken header",
     lambda t, u, s, c: (t / "b.npy").write_bytes(
         b"\x93NUMPY\x01\x00v\x00{'descr': '<f4', 'fortran_order': False, 'shape': (64,   "
         + b" " * 60 + b"\n") and
     ["predict", t / "b.npy", "--checkpoint", c, "--out", t / "o"],
     ["b.npy", "not a readable .npy array"], ["o"]),
    ("simulate --range-max 1e9",
     lambda t, u, s, c: ["simulate", "--out", t / "sim", "--sensor", "kitti64", "--scans", "1",
                         "--range-max", "1e9"], ["--range-max", "at most 250 m"], ["sim"]),
    ("ada --source-epochs -1",
     lambda t, u, s, c: ["train", "--setting", "ada", "--data", u, "--source", u, "--init", c,
                         "--out", t / "o", "--source-epochs", "-1"],
     ["--source-epochs", "must be 0 or more"], ["o"]),
    ("demo --real-data of a missing folder",
     lambda t, u, s, c: ["demo", "--out", t / "demo", "--real-data", t / "nope"],
     ["nope", "no such folder of real scans"], ["demo"]),
    ("render-errors --pred with ids above C",
     lambda t, u, s, c: kitti.write_labels(t / "p.label", np.full(1_500, 99, np.uint32)) or
     ["render-errors", "--data", u, "--scan", "00/000000", "--pred", t / "p.label", "--out",
      t / "e.png"], ["p.label", "holds label 99 outside the task's 0..19"], ["e.png"]),
    ("render-scan --color-by pred with ids above C",
     lambda t, u, s, c: kitti.write_labels(t / "p.label", np.full(1_500, 99, np.uint32)) or
     ["render-scan", "--data", u, "--scan", "00/000000", "--color-by", "pred", "--pred",
      t / "p.label", "--out", t / "e.png"], ["p.label", "holds label 99 outside"], ["e.png"]),
    ("--json into a folder",
     lambda t, u, s, c: (t / "e.json").mkdir() or
     ["evaluate", "--checkpoint", c, "--data", u, "--json", t / "e.json"],
     ["e.json: cannot write"], []),
]


def _spoiled_map(tmp_path, change):
    """The syn2kitti class map as a YAML file that ``change`` spoils."""
    doc = get_task("syn2kitti").to_dict()
    change(doc)
    (tmp_path / "m.yaml").write_text(yaml.safe_dump(doc))
    return tmp_path / "m.yaml"


def _folder_for_scan(tmp_path):
    src = make_kitti(tmp_path / "src", {"00": 2})
    scan = src / "sequences/00/velodyne/000001.bin"
    scan.unlink()
    scan.mkdir()
    return src


@pytest.mark.parametrize("name, setup, fragments, absent", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_and_writes_nothing(made, tmp_path, run_cli, name, setup,
                                                  fragments, absent):
    u, s, checkpoint = _copy(made, tmp_path)
    result = run_cli(*setup(tmp_path, u, s, checkpoint))
    assert_one_line_error(result, *fragments)
    for path in absent:
        assert not (tmp_path / path).exists(), path
    assert not list(tmp_path.rglob("*.tmp*")), "a temporary file was left"

