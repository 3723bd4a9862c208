"""The LiDAR simulator: sensors, scenes, native files, determinism, realism."""

import hashlib
from dataclasses import replace

import numpy as np
import pytest

from pcal.datasets import kitti, nuscenes
from pcal.datasets.classmaps import RAW_CLASSES, TASKS
from pcal.datasets.convert import convert
from pcal.datasets.unified import UnifiedDataset
from pcal.errors import OptionError
from pcal.sim.classes import CODE, NO_POINT, SIM_CLASSES
from pcal.sim.domains import DOMAINS
from pcal.sim.lidar import cast
from pcal.sim.scene import Part
from pcal.sim.sensors import SENSORS, Sensor
from pcal.sim.shapes import box
from pcal.sim.simulate import native_labels, simulate, simulate_scan

POINTS = {"kitti64": (100_000, 130_000), "nuscenes32": (30_000, 35_000),
          "synthetic": (90_000, 131_000), "poss40": (45_000, 72_000)}
TASK_OF = {"kitti64": ("syn2kitti", "target"), "nuscenes32": ("nus2kitti", "source"),
           "synthetic": ("syn2kitti", "source"), "poss40": ("syn2poss", "target")}


@pytest.fixture(scope="module")
def scans():
    """Two scans of each sensor: (SimScan, parts, raw labels)."""
    made = {}
    for name, domain in DOMAINS.items():
        made[name] = []
        for index in range(2):
            scan, parts = simulate_scan(domain, 0, domain.sequence_names(1)[0], index)
            made[name].append((scan, parts, native_labels(domain.dataset, scan, parts)))
    return made


@pytest.mark.parametrize("name", sorted(DOMAINS))
def test_points_labels_and_intensity(scans, name):
    dataset = DOMAINS[name].dataset
    lo, hi = POINTS[name]
    for scan, _, raw in scans[name]:
        kept = raw != NO_POINT
        assert lo <= kept.sum() <= hi, (name, kept.sum())
        assert np.isfinite(scan.xyz).all()
        assert set(np.unique(raw[kept]).tolist()) <= set(RAW_CLASSES[dataset])
        assert scan.intensity.min() >= 0 and scan.intensity.max() <= 1
        assert scan.beam.min() >= 0 and scan.beam.max() < DOMAINS[name].sensor.beams


def test_a_kitti64_street_has_many_classes(scans):
    for _, _, raw in scans["kitti64"]:
        assert len(np.unique(raw[raw != NO_POINT])) >= 12


def test_long_tailed_class_frequencies(scans):
    codes = np.concatenate([s.code for s, _, _ in scans["kitti64"]])
    share = np.bincount(codes, minlength=len(SIM_CLASSES)) / len(codes)
    big = share[[CODE["road"], CODE["building"], CODE["sidewalk"], CODE["vegetation"]]]
    rare = share[[CODE["person"], CODE["bicyclist"], CODE["traffic-sign"], CODE["cone"]]]
    assert big.sum() > 0.5 and rare.max() < 0.01


def test_car_points_lie_inside_their_car(scans):
    domain = DOMAINS["kitti64"]
    checked = 0
    for scan, parts, _ in scans["kitti64"]:
        for instance in np.unique(scan.instance[scan.code == CODE["car"]]):
            meshes = [p.mesh for p in parts if p.instance == instance]
            lo = np.min([m.bounds[0] for m in meshes], axis=0)
            hi = np.max([m.bounds[1] for m in meshes], axis=0)
            world = scan.xyz[scan.instance == instance] + scan.origin
            margin = 4 * domain.sensor.range_noise + 1e-3
            assert (world >= lo - margin).all() and (world <= hi + margin).all()
            checked += 1
    assert checked >= 2


def test_dropout_and_noise_follow_the_sensor():
    sensor = Sensor("test", tuple(np.linspace(-10, -30, 8)), 1000, 2.0, range_min=0.5,
                    range_noise=0.05, dropout=0.1)
    ground = Part(CODE["road"], 0, False, box((400, 400, 1.0), (0, 0, -1.0)))
    scan = cast([ground], sensor, (0, 0, 2.0), np.random.default_rng(0))
    n_rays = 8 * 1000
    assert abs(1 - len(scan.xyz) / n_rays - 0.1) < 0.015
    true_range = 2.0 / np.sin(np.radians(-np.asarray(sensor.elevations)))[scan.beam]
    residual = np.linalg.norm(scan.xyz, axis=1) - true_range
    assert abs(residual.mean()) < 0.005 and abs(residual.std() - 0.05) < 0.004
    ideal = cast([ground], replace(sensor, range_noise=0.0, dropout=0.0), (0, 0, 2.0),
                 np.random.default_rng(0))
    assert len(ideal.xyz) == n_rays
    assert np.allclose(np.linalg.norm(ideal.xyz, axis=1),
                       2.0 / np.sin(np.radians(-np.repeat(sensor.elevations, 1000))), atol=1e-3)


def test_ray_directions():
    sensor = SENSORS["kitti64"]
    d = sensor.ray_directions()
    assert d.shape == (64 * 2048, 3) and np.allclose(np.linalg.norm(d, axis=1), 1, atol=1e-6)
    elevation = np.degrees(np.arcsin(d[:, 2])).reshape(64, 2048)
    assert np.all(np.diff(elevation[:, 0]) < 0)  # top beam first
    assert elevation[0, 0] == pytest.approx(2.0, abs=1e-3)
    assert elevation[-1, 0] == pytest.approx(-24.9, abs=1e-3)


@pytest.mark.parametrize("name", sorted(DOMAINS))
def test_files_convert_through_the_readers(tmp_path, name):
    summary = simulate(tmp_path / "sim", name, 3, sequences=2)
    task, side = TASK_OF[name]
    fmt = DOMAINS[name].dataset
    converted = convert(tmp_path / "sim", tmp_path / "u", fmt, TASKS[task], side=side)
    assert converted.points == summary.points
    assert converted.unknown_ids == {}
    ds = UnifiedDataset(tmp_path / "u")
    assert set(ds.splits) == {"train", "val"}
    assert ds.load(ds.scan_ids("val")[0]).points[:, 3].max() <= 1


def test_nuscenes_files_hold_intensity_0_255_and_ring(tmp_path):
    simulate(tmp_path, "nuscenes32", 2)
    scan = next((tmp_path / "samples/LIDAR_TOP").glob("*.pcd.bin"))
    points = nuscenes.read_points(scan)
    assert points[:, 3].max() > 1 and points[:, 3].max() <= 255
    assert np.array_equal(points[:, 3], np.round(points[:, 3]))
    assert set(np.unique(points[:, 4]).tolist()) <= set(range(32))
    sample = nuscenes.samples_from_tables(tmp_path, tmp_path / "v1.0-trainval")[0]
    assert 31 in np.unique(nuscenes.read_lidarseg(sample.label))  # the ego vehicle


def _digest(root):
    files = sorted(p for p in root.rglob("*") if p.is_file())
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def test_same_arguments_give_identical_bytes_with_any_workers(tmp_path):
    simulate(tmp_path / "a", "kitti64", 3, sequences=2, seed=5)
    simulate(tmp_path / "b", "kitti64", 3, sequences=2, seed=5, workers=2)
    simulate(tmp_path / "c", "kitti64", 3, sequences=2, seed=6)
    a, b, c = (_digest(tmp_path / x) for x in "abc")
    assert a == b
    scan = "sequences/00/velodyne/000000.bin"
    assert a[scan] != c[scan]


@pytest.mark.parametrize("sensor", ["poss40", "nuscenes32"])
def test_interrupted_run_resumes_to_the_same_files(tmp_path, sensor):
    simulate(tmp_path / "full", sensor, 4, sequences=2)

    def stop_after_two():
        stop_after_two.calls += 1
        if stop_after_two.calls == 2:
            raise KeyboardInterrupt

    stop_after_two.calls = 0
    with pytest.raises(KeyboardInterrupt):
        simulate(tmp_path / "part", sensor, 4, sequences=2, on_scan=stop_after_two)
    summary = simulate(tmp_path / "part", sensor, 4, sequences=2)
    assert summary.resumed == 2
    assert _digest(tmp_path / "part") == _digest(tmp_path / "full")


def test_bad_arguments(tmp_path):
    with pytest.raises(OptionError, match="unknown sensor 'vlp16'"):
        simulate(tmp_path / "x", "vlp16", 1)
    with pytest.raises(OptionError, match="cannot fill 2 sequences"):
        simulate(tmp_path / "x", "kitti64", 1, sequences=2)
    simulate(tmp_path / "x", "kitti64", 1)
    with pytest.raises(OptionError, match="other arguments"):
        simulate(tmp_path / "x", "kitti64", 1, seed=1)
    (tmp_path / "y").mkdir()
    (tmp_path / "y" / "mine.txt").write_text("x")
    with pytest.raises(OptionError, match="holds no pcal simulation"):
        simulate(tmp_path / "y", "kitti64", 1)


def test_simulate_cli(tmp_path, run_cli):
    result = run_cli("simulate", "--out", tmp_path / "s", "--sensor", "kitti64", "--scans", "2",
                     "--num-sequences", "2")
    assert result.exit_code == 0, result.output
    assert "Simulated 2 kitti64 scans" in result.stdout and "40 road" in result.stdout
    assert kitti.list_sequences(tmp_path / "s") == ["00", "08"]
    bad = run_cli("simulate", "--out", tmp_path / "t", "--sensor", "hdl32", "--scans", "1")
    assert bad.exit_code == 2 and bad.stderr.count("\n") == 1
    assert "unknown sensor 'hdl32'" in bad.stderr


def _rings(xyz: np.ndarray) -> np.ndarray:
    """Points per ring of a beam-major scan: a ring ends where the azimuth wraps past -pi."""
    azimuth = np.arctan2(xyz[:, 1], xyz[:, 0])
    ring = np.concatenate([[0], np.cumsum(np.diff(azimuth) < -np.pi)])
    return np.bincount(ring)


def _profile(xyz: np.ndarray, ground: np.ndarray) -> dict:
    ranges = np.linalg.norm(xyz, axis=1)
    rings = _rings(xyz)
    return {"points": len(xyz), "rings": len(rings), "median_per_ring": float(np.median(rings)),
            "range_hist": np.histogram(ranges, [0, 5, 10, 20, 30, 40, 50, 60, 80])[0]
            / len(ranges), "ground_share": float(ground.mean())}


def test_kitti64_looks_like_the_real_scan(real, scans, capsys):
    """Ring structure, range histogram and ground share against real SemanticKITTI 00/000000."""
    root = real / "semantickitti/sequences/00"
    xyz = kitti.read_points(root / "velodyne/000000.bin")[:, :3]
    raw = kitti.read_labels(root / "labels/000000.label") & 0xFFFF
    ground_ids = [40, 44, 48, 49, 60, 72]
    reference = _profile(xyz, np.isin(raw, ground_ids))
    with capsys.disabled():
        print(f"\nreal  {_fmt(reference)}")
    ground_shares = []
    for scan, _, labels in scans["kitti64"]:
        kept = labels != NO_POINT
        sim = _profile(scan.xyz[kept], np.isin(labels[kept], ground_ids))
        with capsys.disabled():
            print(f"sim   {_fmt(sim)}")
        assert abs(sim["rings"] - reference["rings"]) <= 8  # 64 beams, a few split rings
        assert abs(sim["median_per_ring"] / reference["median_per_ring"] - 1) < 0.1
        total_variation = 0.5 * np.abs(sim["range_hist"] - reference["range_hist"]).sum()
        assert total_variation < 0.3, total_variation
        assert 0.75 < sim["points"] / reference["points"] < 1.05
        ground_shares.append(sim["ground_share"])
    # one street is more open or closed than another: the mean share is held, not each scan's
    assert abs(np.mean(ground_shares) - reference["ground_share"]) < 0.1


def _fmt(p: dict) -> str:
    hist = " ".join(f"{v:.2f}" for v in p["range_hist"])
    return (f"points {p['points']:>7,}  rings {p['rings']}  median/ring "
            f"{p['median_per_ring']:.0f}  ground {p['ground_share']:.2f}  "
            f"range hist (0-5-10-20-30-40-50-60-80 m) {hist}")
