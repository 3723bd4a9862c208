"""The compiled sparse-convolution kernel (``kernels.cpp``) and the choice between it and the
pure-torch path.

``make install`` builds it with the system's g++ (``python -m pcal.nn.kernels build``), once
per instruction set this CPU has (AVX2, and AVX-512 where present), into ``pcal/nn/_build/``,
for the torch it is built against. At run time the best variant the CPU runs is loaded; the
pure-torch path is used where none is built, it cannot be loaded, the CPU lacks AVX2, the
tensors are not float32 on the CPU, or ``PCAL_KERNELS=torch`` asks for it. The pure-torch
path is also the reference the tests hold the kernel to.

    python -m pcal.nn.kernels build      # compile (about a minute a variant on 2 cores)
    python -m pcal.nn.kernels status     # which path runs here, and why
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import subprocess
import sys
import sysconfig
import tempfile
from importlib import metadata
from pathlib import Path

SOURCE = Path(__file__).with_name("kernels.cpp")
BUILD = Path(__file__).with_name("_build")
#: Instruction sets, best first: the CPU flags each needs and the compiler flags it takes.
VARIANTS = {
    "avx512": ({"avx512f", "avx512vl", "avx2", "fma"},
               ["-mavx512f", "-mavx512vl", "-mavx2", "-mfma", "-mprefer-vector-width=512"]),
    "avx2": ({"avx2", "fma"}, ["-mavx2", "-mfma"]),
}
#: ``PCAL_KERNELS=torch`` forces the pure-torch path.
ENV = "PCAL_KERNELS"


def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> set[str]:
    """The first processor's feature flags (empty where they cannot be read)."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "flags":
            return set(value.split())
    return set()


def variants_here(flags: set[str] | None = None) -> list[str]:
    """The variants this CPU runs, best first."""
    flags = cpu_flags() if flags is None else flags
    return [name for name, (needs, _) in VARIANTS.items() if needs <= flags]


def library_path(variant: str) -> Path:
    """Where ``variant``'s library is, for the installed torch and this source (an older
    build is not loaded)."""
    source = hashlib.sha256(SOURCE.read_bytes()).hexdigest()[:12]
    return BUILD / f"pcal_kernels_{variant}_torch{metadata.version('torch')}_{source}.so"


def build(variants: list[str] | None = None, echo=print) -> list[Path]:
    """Compile ``variants`` (default: every one this CPU runs) and return their libraries;
    raises ``RuntimeError`` with the compiler's first lines where one fails."""
    import torch
    import torch.utils.cpp_extension as ext

    made = []
    for variant in variants or variants_here():
        out = library_path(variant)
        out.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
            partial = Path(tmp) / out.name
            command = ["g++", "-O3", "-std=c++17", "-shared", "-fPIC", "-fopenmp",
                       *VARIANTS[variant][1],
                       f"-D_GLIBCXX_USE_CXX11_ABI={int(torch._C._GLIBCXX_USE_CXX11_ABI)}",
                       *(f"-I{p}" for p in ext.include_paths()),
                       f"-I{sysconfig.get_paths()['include']}", str(SOURCE), "-o", str(partial),
                       *(f"-L{p}" for p in ext.library_paths()),
                       *(f"-Wl,-rpath,{p}" for p in ext.library_paths()),
                       "-ltorch", "-ltorch_cpu", "-lc10"]
            echo(f"building {out.name} ({variant})")
            done = subprocess.run(command, capture_output=True, text=True)
            if done.returncode != 0:
                raise RuntimeError(f"g++ failed building {variant}: "
                                   + "\n".join(done.stderr.splitlines()[:5]))
            os.replace(partial, out)
        for stale in out.parent.glob(f"pcal_kernels_{variant}_*.so"):
            if stale != out:  # an older source's or torch's
                stale.unlink()
        made.append(out)
    return made


def status() -> tuple[str | None, str]:
    """The variant that runs here (None: the pure-torch path) and why, without loading
    torch."""
    if os.environ.get(ENV) == "torch":
        return None, f"pure torch ({ENV}=torch)"
    here = variants_here()
    if not here:
        return None, "pure torch (this CPU has no AVX2)"
    for variant in here:
        if library_path(variant).is_file():
            return variant, f"compiled kernels ({variant.upper()})"
    return None, "pure torch (not built: make install, or python -m pcal.nn.kernels build)"


_TORCH_FORCED = False


@contextlib.contextmanager
def torch_path():
    """Inside, the pure-torch path runs even where the kernel is loaded (the benchmarks'
    and tests' comparison)."""
    global _TORCH_FORCED
    before, _TORCH_FORCED = _TORCH_FORCED, True
    try:
        yield
    finally:
        _TORCH_FORCED = before


def active() -> bool:
    """Whether the compiled kernel runs now: loaded, and not inside :func:`torch_path`."""
    return not _TORCH_FORCED and loaded()


@functools.cache
def loaded() -> bool:
    """Whether the compiled kernel is loaded (loading it once; False where :func:`status`
    says the pure-torch path, or loading fails)."""
    variant, _ = status()
    if variant is None:
        return False
    import torch

    try:
        torch.ops.load_library(str(library_path(variant)))
    except (OSError, RuntimeError):
        return False
    return True


def offset_pairs(keys, order, deltas):
    """Per key delta (an offset's), the voxels (``order`` of the sorted ``keys``) whose key
    plus it is another voxel's: (outputs, inputs) concatenated in delta order, each delta's in
    the order of the sorted keys, and the (D,) count of each delta's (see ``kernels.cpp``)."""
    import torch

    return torch.ops.pcal.offset_pairs(keys, order, deltas)


def tile_pairs(src, dst, bounds, rows: int, tile: int):
    """The pairs (``src``, ``dst``, segments by ``bounds``) ordered by tile of ``tile``
    destination rows, then by segment: (src, dst) as int32 and the (tiles * S + 1,) start of
    each tile's segment (see ``kernels.cpp``)."""
    import torch

    return torch.ops.pcal.tile_pairs(src, dst, bounds, rows, tile)


def neighbour_sum(feats, weight, tiled, seg_k, tile: int, rows: int, base=None):
    """``base[d] + feats[s] @ weight[k]`` (base 0 where None) summed over the pairs
    (s, d, k) of ``tiled``, the pairs as :func:`tile_pairs` orders them, for ``rows`` rows d
    (see ``kernels.cpp``)."""
    import torch

    return torch.ops.pcal.neighbour_sum(feats, weight, *tiled, seg_k, tile, rows, base)


def neighbour_weight_grad(feats, grad, segments, offsets: int):
    """Per offset k, the sum of ``outer(feats[s], grad[d])`` over its pairs (s, d): a
    convolution's weight gradient, (``offsets``, Ci, Co) (see ``kernels.cpp``)."""
    import torch

    return torch.ops.pcal.neighbour_weight_grad(feats, grad, *segments, offsets)


def batch_norm_forward(x, weight, bias, eps: float, relu: bool = False):
    """A batch norm in training over the rows of ``x`` (N, C), and a ReLU after it where
    ``relu``: (y, mean, invstd, biased variance) (see ``kernels.cpp``)."""
    import torch

    return torch.ops.pcal.batch_norm_forward(x, weight, bias, eps, relu)


def batch_norm_backward(grad, x, mean, invstd, weight, relu_out=None):
    """The gradients (of x, weight, bias) of :func:`batch_norm_forward`'s y; ``relu_out``:
    its y where it took the ReLU."""
    import torch

    return torch.ops.pcal.batch_norm_backward(grad, x, mean, invstd, weight, relu_out)


def main(argv: list[str]) -> int:
    command = argv[0] if argv else "status"
    if command == "build":
        if not variants_here():
            print("pcal: this CPU has no AVX2: the pure-torch path will be used")
            return 0
        try:
            build()
        except (RuntimeError, OSError) as e:
            print(f"pcal: the compiled kernels could not be built ({e}); the pure-torch path "
                  "will be used", file=sys.stderr)
            return 0
    print(status()[1])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
