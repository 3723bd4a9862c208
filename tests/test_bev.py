"""PolarNet's polar grid: cells, bounds, the points a column encodes, and logits back to every
point."""

import math

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pcal.nn.bev import MAX_POINTS, PolarGrid, PolarNet
from pcal.nn.models import VoxelInput, first_in_groups

SMALL = {"polar_rho_cells": 32, "polar_phi_cells": 48, "polar_z_cells": 8}


def _batch(xyz, scan=None) -> VoxelInput:
    xyz = torch.as_tensor(np.asarray(xyz, np.float32))
    feats = torch.cat([xyz, torch.zeros(len(xyz), 1)], dim=1)
    scan = torch.zeros(len(xyz), dtype=torch.int64) if scan is None else torch.as_tensor(scan)
    coords = torch.column_stack([scan, torch.zeros(len(scan), 3, dtype=torch.int64)])
    return VoxelInput(coords, feats, torch.arange(len(xyz)), feats)


def test_cells_follow_the_official_polar_grid_and_clip_at_its_bounds():
    grid = PolarGrid(rho_cells=48, phi_cells=360, z_cells=10, rho_min=3, rho_max=50,
                     z_min=-3, z_max=1.5)
    xyz = torch.tensor([[0.0, 3.0, -3.0],     # the lower corner: rho 3, phi 0 (atan2(x, y))
                        [0.0, 50.0, 1.5],     # the far top edge
                        [0.0, 1.0, -9.0],     # too near and too low: clipped to cell 0
                        [0.0, -80.0, 9.0]])   # too far and too high, at phi = pi
    polar, cell = grid.cells(xyz)
    assert torch.allclose(polar[0], torch.tensor([3.0, 0.0, -3.0]))
    assert cell[:, 0].tolist() == [0, 47, 0, 47]
    assert cell[:, 2].tolist() == [0, 9, 0, 9]
    # phi 0 is the middle: pi / (2 pi / 359) = 179.5 (the cells are range / (cells - 1) wide)
    assert cell[0, 1] == cell[1, 1] == 179 and cell[3, 1] == 359


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 3000), st.integers(1, 6), st.integers(0, 10_000))
def test_each_column_keeps_its_first_points_up_to_the_cap(n, columns, seed):
    rng = np.random.default_rng(seed)
    column = torch.as_tensor(rng.integers(0, columns, n))
    order = torch.as_tensor(rng.permutation(n))
    kept = first_in_groups(column, MAX_POINTS, order)
    for c in torch.unique(column):
        mine = order[column[order] == c]  # the column's points in `order`
        expected = torch.zeros(n, dtype=torch.bool)
        expected[mine[:MAX_POINTS]] = True
        assert torch.equal(kept & (column == c), expected)


def test_every_point_gets_the_logits_of_its_own_cell_in_the_input_order():
    torch.manual_seed(0)
    net = PolarNet(4, 3, 0.25, **SMALL).eval()
    rng = np.random.default_rng(1)
    angle = rng.uniform(-math.pi, math.pi, 300)
    xyz = np.column_stack([10 * np.cos(angle), 10 * np.sin(angle), rng.uniform(-2, 1, 300)])
    crowd = np.tile([[5.0, 5.0, 0.0]], (100, 1))  # 100 points in one cell: over the cap
    points = np.vstack([xyz, crowd])
    scan = np.r_[np.zeros(200, int), np.ones(200, int)]
    logits = net(_batch(points, scan))
    assert logits.shape == (400, 3) and torch.all(torch.isfinite(logits))
    assert torch.all(logits[300:] == logits[300])  # one cell, one row of logits
    order = rng.permutation(400)
    again = net(_batch(points[order], scan[order]))
    assert torch.allclose(again, logits[order], atol=1e-5)
    single = net(_batch([[7.0, -2.0, 0.5]]))
    assert single.shape == (1, 3)
