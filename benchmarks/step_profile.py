"""Where a MinkUNet training step's time goes: torch's profiler over a few steps on one of
the step benchmark's scans (the real one, or the simulated one at the label-efficiency grid),
its operators summed into kernel maps, gathers, matmuls, scatters, batch norm, the loss and
the rest (self CPU time, so nothing is counted twice).

    python -m benchmarks.step_profile [--scan real|simulated] [--width 0.25] [--threads 1]
                                      [--steps 2] [--path torch]
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import torch

from benchmarks.minkunet_step import SCANS, load_batch, pcal_step

#: Operator name fragments -> the part of the step they belong to (first match wins).
CATEGORIES = [
    ("kernel maps", ("sort", "searchsorted", "unique", "nonzero", "bincount", "remainder",
                     "floor_divide", "div", "bitwise", "__lshift__", "__rshift__", "__or__",
                     "__and__", "eq", "clamp")),
    ("batch norm", ("batch_norm",)),  # torch's or the compiled kernel's
    ("compiled kernel", ("pcal::",)),
    ("gathers", ("index_select", "gather", "index")),
    ("matmuls", ("mm", "matmul", "addmm", "linear")),
    ("scatters", ("index_add", "scatter")),
    ("loss", ("cross_entropy", "log_softmax", "nll_loss", "softmax")),
    ("elementwise", ("relu", "threshold", "add", "mul", "sub", "cat", "copy", "fill", "zero")),
    ("allocation", ("empty", "zeros", "new_")),
    ("optimizer", ("sgd", "_foreach")),
]


def category(name: str) -> str:
    name = name.removeprefix("aten::")
    for part, fragments in CATEGORIES:
        if any(f in name for f in fragments):
            return part
    return "other"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scan", choices=["real", "simulated"], default="real")
    parser.add_argument("--width", type=float, default=0.25)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--steps", type=int, default=2)
    parser.add_argument("--path", choices=["compiled", "torch"], default="compiled",
                        help="the sparse convolution's path (compiled: where it is built)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    scan = next(name for name in SCANS if name.startswith(args.scan))
    step = pcal_step(load_batch(*SCANS[scan]), args.width, path=args.path)
    for _ in range(3):  # warm-up (the allocator settles after the first steps)
        step()
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        for _ in range(args.steps):
            step()
    parts: dict[str, float] = defaultdict(float)
    ops: dict[str, float] = defaultdict(float)
    for event in prof.key_averages():
        seconds = event.self_cpu_time_total / 1e6 / args.steps
        parts[category(event.key)] += seconds
        ops[event.key] += seconds
    total = sum(parts.values())
    print(f"{scan}, width {args.width}, {args.threads} thread(s): {total:.3f} s per step (self CPU "
          "time of torch operators)")
    for part, seconds in sorted(parts.items(), key=lambda kv: -kv[1]):
        print(f"  {part:12s} {seconds:7.3f} s  {100 * seconds / total:5.1f}%")
    print("top operators:")
    for name, seconds in sorted(ops.items(), key=lambda kv: -kv[1])[:15]:
        print(f"  {name:40s} {seconds:7.3f} s ({category(name)})")


if __name__ == "__main__":
    main()
