"""Sparse tensors and their kernel maps.

A :class:`SparseTensor` holds voxel coordinates ``(N, 4)`` int64 = (batch, x, y, z) in units of
the finest grid (at stride ``s`` every coordinate is a multiple of ``s``), features ``(N, C)`` and
the stride. Kernel maps (which input voxel feeds which output voxel through which kernel offset)
come from int64 keys, a sort and a search of the sorted keys; they live in a
:class:`KernelMaps` cache that every tensor of one forward pass shares, so each map is built
once and reused by every layer at the same stride.
"""

from __future__ import annotations

import functools
import itertools
import warnings
from dataclasses import dataclass, field

import torch

from pcal.nn import kernels

COORD_BITS = 18
_OFFSET = 1 << (COORD_BITS - 1)
_MASK = (1 << COORD_BITS) - 1


def pack(coords: torch.Tensor) -> torch.Tensor:
    """(N, 4) int64 (batch, x, y, z) -> (N,) int64 keys, monotonic in (batch, x, y, z)."""
    c = coords[:, 1:] + _OFFSET
    b = coords[:, 0]
    return (((b << COORD_BITS | c[:, 0]) << COORD_BITS | c[:, 1]) << COORD_BITS) | c[:, 2]


def unpack(keys: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`pack`."""
    return torch.stack([keys >> (3 * COORD_BITS),
                        ((keys >> (2 * COORD_BITS)) & _MASK) - _OFFSET,
                        ((keys >> COORD_BITS) & _MASK) - _OFFSET,
                        (keys & _MASK) - _OFFSET], dim=1)


def key_shift(shifts: torch.Tensor) -> torch.Tensor:
    """(S, 4) coordinate shifts -> (S,) what each adds to a key: ``pack(c + shift)`` is
    ``pack(c) + key_shift(shift)`` wherever both stay inside the packed range."""
    return pack(shifts) - pack(torch.zeros_like(shifts))


def kernel_offsets(kernel: int) -> torch.Tensor:
    """(kernel**3, 3) offsets in the order of a dense weight's (x, y, z) kernel axes."""
    r = range(-(kernel // 2), kernel // 2 + 1) if kernel % 2 else range(kernel)
    return torch.tensor(list(itertools.product(r, r, r)), dtype=torch.int64)


@dataclass(frozen=True)
class OffsetPairs:
    """Per kernel offset, the input and output voxel indices it connects (and the
    :class:`PairPlan` of each use, built once)."""

    inputs: list[torch.Tensor]
    outputs: list[torch.Tensor]
    plans: dict = field(default_factory=dict, compare=False, repr=False)

    def plan(self, skip: int | None, n_in: int, n_out: int) -> PairPlan:
        """The pairs of every offset but ``skip`` (and the empty ones), joined, with the
        matrices that sum them into ``n_out`` outputs and back into ``n_in`` inputs."""
        key = (skip, n_in, n_out)
        if key not in self.plans:
            offsets = [k for k, i in enumerate(self.inputs) if k != skip and len(i)]
            self.plans[key] = PairPlan.of(self, offsets, n_in, n_out)
        return self.plans[key]


def _summing_matrix(rows: torch.Tensor, num_rows: int) -> torch.Tensor:
    """The (num_rows, P) CSR matrix with a 1 at (rows[p], p): ``matrix @ values`` adds each
    value (P, C) into its row, like ``index_add``, but one output row at a time (no write
    conflicts, so it runs on every thread, and no (P, C) index as ``scatter_add`` builds)."""
    order = torch.argsort(rows, stable=True)
    crow = torch.zeros(num_rows + 1, dtype=torch.int64, device=rows.device)
    torch.cumsum(torch.bincount(rows, minlength=num_rows), 0, out=crow[1:])
    ones = torch.ones(len(rows), device=rows.device)
    with warnings.catch_warnings():  # "CSR support is in beta": sparse.mm of CSR is tested here
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, order, ones, size=(num_rows, len(rows)),
                                       check_invariants=False)


@dataclass(frozen=True)
class PairPlan:
    """The joined pairs of some offsets: ``inputs`` / ``outputs`` (P,) among ``n_in`` input
    and ``n_out`` output voxels, each offset's ``sizes`` and (start, end) ``bounds`` in them;
    the summing matrices and the compiled kernel's orders are made from them when asked."""

    offsets: list[int]
    sizes: list[int]
    bounds: list[tuple[int, int]]
    inputs: torch.Tensor
    outputs: torch.Tensor
    n_in: int
    n_out: int

    @functools.cached_property
    def to_outputs(self) -> torch.Tensor:
        """(n_out, P): the matrix that sums the pairs' products into their outputs."""
        return _summing_matrix(self.outputs, self.n_out)

    @functools.cached_property
    def to_inputs(self) -> torch.Tensor:
        """(n_in, P): the matrix that sums the pairs' gradients into their inputs."""
        return _summing_matrix(self.inputs, self.n_in)

    @functools.cached_property
    def segments(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The compiled kernel's view of the pairs in offset order: inputs and outputs as
        int32, the (S + 1,) segment bounds and the (S,) offset of each segment."""
        ends = [0, *(hi for _, hi in self.bounds)]
        return (self.inputs.to(torch.int32), self.outputs.to(torch.int32),
                torch.tensor(ends, dtype=torch.int64), torch.tensor(self.offsets))

    def tiles(self, of_outputs: bool, tile: int) -> tuple[torch.Tensor, torch.Tensor,
                                                          torch.Tensor]:
        """The pairs ordered by tile of ``tile`` output rows (``of_outputs``; else input
        rows), then by offset: (other side, rows, ptr) for the compiled kernel, made once."""
        key = ("tiles", of_outputs, tile)
        if key not in self.__dict__:
            rows, other = (self.outputs, self.inputs) if of_outputs else (self.inputs,
                                                                          self.outputs)
            count = self.n_out if of_outputs else self.n_in
            self.__dict__[key] = kernels.tile_pairs(other, rows, self.segments[2], count,
                                                    tile)
        return self.__dict__[key]

    @classmethod
    def of(cls, pairs: OffsetPairs, offsets: list[int], n_in: int, n_out: int) -> PairPlan:
        """The plan of ``offsets`` of ``pairs``."""
        device = pairs.inputs[0].device
        empty = torch.zeros(0, dtype=torch.int64, device=device)
        inputs = torch.cat([pairs.inputs[k] for k in offsets]) if offsets else empty
        outputs = torch.cat([pairs.outputs[k] for k in offsets]) if offsets else empty
        sizes = [len(pairs.inputs[k]) for k in offsets]
        ends = list(itertools.accumulate(sizes))
        return cls(offsets, sizes, list(zip([0, *ends[:-1]], ends)), inputs, outputs, n_in,
                   n_out)


@dataclass(frozen=True)
class Downsample:
    """How the voxels at one stride fold into their parents at twice the stride.

    ``parent`` (N,) is each fine voxel's coarse voxel; ``pairs`` groups fine voxels by their
    position in the 2 x 2 x 2 cell (the kernel offset of a stride-2 convolution).
    """

    coarse_coords: torch.Tensor
    parent: torch.Tensor
    pairs: OffsetPairs

    @functools.cached_property
    def transposed(self) -> OffsetPairs:
        """The pairs from the coarse voxels back to the fine ones (a transposed
        convolution's)."""
        return OffsetPairs(self.pairs.outputs, self.pairs.inputs)


@dataclass
class KernelMaps:
    """The cache of one forward pass: coordinates per stride and the maps built on them."""

    coords: dict[int, torch.Tensor] = field(default_factory=dict)
    submanifold: dict[tuple[int, int], OffsetPairs] = field(default_factory=dict)
    downsample: dict[int, Downsample] = field(default_factory=dict)


def submanifold_pairs(coords: torch.Tensor, stride: int, kernel: int) -> OffsetPairs:
    """Pairs (input j, output i) with coord_j = coord_i + offset * stride, for every offset.

    Offsets o and -o give mirrored pairs, so only the half of the offsets after the centre are
    looked up, in the sorted keys (the compiled kernel's merge where it runs, else
    :func:`_half_pairs`). The centre pairs each voxel with itself.
    """
    device = coords.device
    sorted_keys, order = torch.sort(pack(coords))
    offsets = kernel_offsets(kernel).tolist()
    center = len(offsets) // 2
    half = offsets[center + 1:]
    if device.type == "cpu" and kernels.active():
        shifts = torch.tensor([[0, *o] for o in half], dtype=torch.int64).reshape(-1, 4) * stride
        outs, ins, counts = kernels.offset_pairs(sorted_keys, order, key_shift(shifts))
        found = dict(enumerate(zip(outs.split(counts.tolist()), ins.split(counts.tolist())),
                               center + 1))
    else:
        found = _half_pairs(sorted_keys, order, offsets, stride)
    everyone = torch.arange(len(coords), device=device)
    inputs, outputs = [everyone] * len(offsets), [everyone] * len(offsets)
    for k, (out_i, in_j) in found.items():
        inputs[k], outputs[k] = in_j, out_i
        inputs[2 * center - k], outputs[2 * center - k] = out_i, in_j  # offset -o: mirrored
    return OffsetPairs(inputs, outputs)


def _half_pairs(sorted_keys: torch.Tensor, order: torch.Tensor, offsets: list[list[int]],
                stride: int) -> dict[int, tuple[torch.Tensor, torch.Tensor]]:
    """Offset index -> (outputs, inputs) of the offsets after the centre, in torch. Keys are
    sorted with z in the lowest bits, so the offsets (dx, dy, z0..z1) of one column land on
    consecutive sorted positions: one ``searchsorted`` per column of offsets finds the first,
    and each next one is a step and a comparison."""
    device = sorted_keys.device
    center = len(offsets) // 2
    n, last = len(sorted_keys), max(len(sorted_keys) - 1, 0)
    found: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
    for column in sorted({(o[0], o[1]) for o in offsets[center + 1:]}):
        dzs = [o[2] for o in offsets[center + 1:] if (o[0], o[1]) == column]
        start = torch.tensor([[0, column[0] * stride, column[1] * stride, dzs[0] * stride]],
                             device=device)
        query = sorted_keys + key_shift(start)
        pos = torch.searchsorted(sorted_keys, query) if n else query
        for dz in dzs:
            hit = sorted_keys[pos.clamp(max=last)] == query if n else query.bool()
            rows = hit.nonzero().flatten()
            k = offsets.index([column[0], column[1], dz])
            found[k] = (order[rows], order[pos[rows]])  # (output i, input j)
            pos = pos + hit
            query = query + stride
    return found


def downsample(coords: torch.Tensor, stride: int) -> Downsample:
    """Fold voxels at ``stride`` into their parents at ``2 * stride``."""
    parent_coords = coords.clone()
    parent_coords[:, 1:] = torch.div(coords[:, 1:], 2 * stride, rounding_mode="floor") * (
        2 * stride)
    unique_keys, parent = torch.unique(pack(parent_coords), return_inverse=True)
    cell = torch.remainder(torch.div(coords[:, 1:], stride, rounding_mode="floor"), 2)
    offset_index = cell[:, 0] * 4 + cell[:, 1] * 2 + cell[:, 2]
    inputs = [torch.nonzero(offset_index == k).flatten() for k in range(8)]
    return Downsample(unpack(unique_keys), parent,
                      OffsetPairs(inputs, [parent[i] for i in inputs]))


@dataclass
class SparseTensor:
    """Sparse voxels: coordinates (N, 4) int64, features (N, C), stride, shared map cache."""

    coords: torch.Tensor
    feats: torch.Tensor
    stride: int = 1
    maps: KernelMaps = field(default_factory=KernelMaps)

    def __post_init__(self) -> None:
        self.maps.coords.setdefault(self.stride, self.coords)

    def with_feats(self, feats: torch.Tensor) -> SparseTensor:
        """The same voxels with other features."""
        return SparseTensor(self.coords, feats, self.stride, self.maps)

    def submanifold_pairs(self, kernel: int) -> OffsetPairs:
        """The (cached) submanifold kernel map of this tensor's voxels."""
        key = (self.stride, kernel)
        if key not in self.maps.submanifold:
            self.maps.submanifold[key] = submanifold_pairs(self.coords, self.stride, kernel)
        return self.maps.submanifold[key]

    def downsample(self) -> Downsample:
        """The (cached) map from this stride to twice it."""
        if self.stride not in self.maps.downsample:
            self.maps.downsample[self.stride] = downsample(self.coords, self.stride)
        return self.maps.downsample[self.stride]
