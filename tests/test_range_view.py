"""SalsaNext's range image: projection, back-projection, and the network training on it."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pcal.nn import build_network
from pcal.nn.models import VoxelInput
from pcal.nn.range_view import RangeProjection, SalsaNext, knn_log_probabilities
from pcal.train.losses import segmentation_loss
from tests.test_backbones import SMALL as BACKBONES_SMALL

SMALL = BACKBONES_SMALL["salsanext"]


def _points(xyz, intensity=None) -> torch.Tensor:
    xyz = torch.as_tensor(np.asarray(xyz, np.float32))
    intensity = torch.zeros(len(xyz), 1) if intensity is None else intensity
    return torch.cat([xyz, intensity], dim=1)


def _batch(point_feats: torch.Tensor, scan: torch.Tensor | None = None) -> VoxelInput:
    """Each point its own voxel (the range view does not use the voxels, but their scan)."""
    scan = torch.zeros(len(point_feats), dtype=torch.int64) if scan is None else scan
    coords = torch.column_stack([scan, torch.zeros(len(scan), 3, dtype=torch.int64)])
    return VoxelInput(coords, point_feats, torch.arange(len(point_feats)), point_feats)


def test_straight_ahead_is_the_middle_column_and_the_fov_spans_the_rows():
    projection = RangeProjection(rows=28, cols=360, fov_up=3.0, fov_down=-25.0)
    elevation = np.radians([2.9, -24.9, 20.0, -60.0])  # the last two outside the fov
    xyz = np.column_stack([np.cos(elevation), np.zeros(4), np.sin(elevation)]) * 10
    row, col = projection.pixels(torch.tensor(xyz, dtype=torch.float32))
    assert col.tolist() == [180] * 4
    assert row.tolist() == [0, 27, 0, 27]  # outside the fov: clipped to the edge rows
    left = projection.pixels(torch.tensor([[0.0, 10.0, 0.0]]))[1]  # +y: 90 degrees left
    assert left.item() == 90


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 400), st.integers(0, 2), st.integers(0, 10_000))
def test_every_point_has_one_pixel_and_each_pixel_shows_its_nearest_point(n, spread, seed):
    rng = np.random.default_rng(seed)
    xyz = rng.normal(0, [20, 20, 2], (n, 3)) * 10.0 ** -spread  # spread 2: crowded pixels
    feats = _points(xyz, torch.as_tensor(rng.random((n, 1)), dtype=torch.float32))
    scan = torch.as_tensor(rng.integers(0, 2, n))
    projection = RangeProjection(rows=8, cols=32)
    image, pixel = projection.images(feats, scan, 2)
    assert image.shape == (2, 6, 8, 32) and pixel.shape == (n,)
    assert torch.all((pixel >= 0) & (pixel < 2 * 8 * 32))
    flat = image.permute(0, 2, 3, 1).reshape(-1, 6)
    depth = feats[:, :3].norm(dim=1)
    for p in torch.unique(pixel):
        mine = torch.nonzero(pixel == p).flatten()
        nearest = mine[torch.argmin(depth[mine])]
        assert flat[p, 5] == 1  # occupied
        assert torch.allclose(flat[p, 0] * 12.32 + 12.12, depth[nearest], atol=1e-4)
    assert int(flat[:, 5].sum()) == len(torch.unique(pixel))  # no other pixel is occupied


def test_the_logits_go_back_to_every_point_in_the_input_order():
    """Points on one pixel (one hiding the others) and a scan of one point all get logits,
    those of a pixel the same."""
    torch.manual_seed(0)
    net = SalsaNext(4, 5, 0.25, **SMALL).eval()
    ray = np.outer([5.0, 10.0, 20.0], [1.0, 0.2, -0.1])  # three points on one ray
    feats = _points(np.vstack([ray, [[-3.0, 4.0, 0.0]]]))
    logits = net(_batch(feats, torch.tensor([0, 0, 0, 1])))
    assert logits.shape == (4, 5)
    assert torch.equal(logits[0], logits[1]) and torch.equal(logits[1], logits[2])
    reordered = net(_batch(feats[[3, 2, 1, 0]], torch.tensor([1, 0, 0, 0])))
    assert torch.allclose(reordered, logits[[3, 2, 1, 0]], atol=1e-5)
    single = net(_batch(_points([[7.0, -2.0, 0.5]])))
    assert single.shape == (1, 5) and torch.all(torch.isfinite(single))


@pytest.mark.parametrize("rows, cols", [(16, 128), (40, 100)])  # 40 x 100: padded to 48 x 112
def test_any_image_size_trains_a_step(rows, cols):
    net = build_network("salsanext", 4, 3, 0.25, range_rows=rows, range_cols=cols)
    feats = _points(np.random.default_rng(0).normal(0, 10, (500, 3)))
    loss = segmentation_loss(net(_batch(feats)), torch.randint(1, 4, (500,)))
    loss.backward()
    assert torch.isfinite(loss)


def test_knn_labels_a_hidden_point_by_the_surface_it_lies_on():
    """A wall at 20 m behind a pole at 5 m that hides one wall point: with the
    post-processing the hidden point takes the wall's class, the pole keeps its own."""
    rows, cols = 5, 7
    ranges = torch.full((1, rows, cols), 20.0)
    ranges[0, 2, 3] = 5.0  # the pole's pixel
    logits = torch.zeros(1, 2, rows, cols)
    logits[0, 0] = 4.0  # the wall: class 0
    logits[0, :, 2, 3] = torch.tensor([0.0, 4.0])  # the pole: class 1
    pixel = torch.tensor([2 * cols + 3, 2 * cols + 3, 0])  # the pole, the hidden point, a corner
    depth = torch.tensor([5.0, 20.0, 20.0])
    probabilities = knn_log_probabilities(logits, ranges, pixel, depth).exp()
    assert probabilities.argmax(dim=1).tolist() == [1, 0, 0]
    assert torch.allclose(probabilities.sum(dim=1), torch.ones(3))
    assert torch.allclose(probabilities[0], logits[0, :, 2, 3].softmax(0))  # only its own


def test_knn_is_a_switch_of_evaluation_only():
    torch.manual_seed(0)
    plain = SalsaNext(4, 5, 0.25, **SMALL)
    knn = SalsaNext(4, 5, 0.25, **SMALL, range_knn=True)
    knn.load_state_dict(plain.state_dict())
    feats = _points(np.random.default_rng(0).normal(0, 10, (300, 3)))
    plain.train(), knn.train()
    torch.manual_seed(1)
    a = plain(_batch(feats))
    torch.manual_seed(1)
    assert torch.equal(a, knn(_batch(feats)))  # training: the network's own logits
    plain.eval(), knn.eval()
    refined = knn(_batch(feats))
    assert refined.shape == (300, 5) and torch.allclose(refined.exp().sum(dim=1),
                                                        torch.ones(300), atol=1e-5)
