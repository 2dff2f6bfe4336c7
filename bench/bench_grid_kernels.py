"""The block grids' CPU kernels compiled against eager, on inputs the size of a training step's reads.

    python bench/bench_grid_kernels.py             # ~1-2 min (the first run compiles)
    python bench/bench_grid_kernels.py --threads 2 --repeat 50

For each kernel of ``opennerf_core/grid_kernels.py`` (the grid read's corner rows, its backward scatter, the
optimiser's step on the touched rows) the same inputs go through the compiled function and the eager one; the outputs
are checked equal (rows exactly, values to 1e-5) and the median milliseconds per call are printed. Sizes: a step
without depth reads ~97,000 density samples per pass (four density grids of 1 channel) and ~49,000 shaded samples
(colour grids of 8 channels, embedding grids of 16). The machine should be quiet.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from opennerf_core import grid_kernels as gk  # noqa: E402


def timed(fn, args: tuple, repeat: int) -> float:  # noqa: ANN001
    fn(*args)
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn(*args)
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1000.0


def corner_case(points: int, n: int) -> tuple:
    dims, lo = torch.tensor([40, 40, 20]), torch.tensor([-20, -20, -2])
    index = torch.full((40 * 40 * 20,), -1, dtype=torch.int32)
    index[torch.randperm(index.numel())[:8000]] = torch.arange(8000, dtype=torch.int32)
    pts = torch.rand(points, 3) * torch.tensor([3.0, 3.0, 1.0]) - torch.tensor([1.5, 1.5, 0.1])
    return pts, index, lo, dims, torch.tensor(0.01 * (8 // n)), n, 8000 * n**3


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=20)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rows_out = []
    for n in (8, 1):  # finest density grid, coarsest
        case = corner_case(97_000, n)
        compiled, eager = gk.fast_corner_rows_weights, gk.corner_rows_weights
        (r1, w1), (r2, w2) = compiled(*case), eager(*case)
        assert torch.equal(r1, r2) and torch.allclose(w1, w2, atol=1e-6)
        rows_out.append((f"corner rows, 97,000 points, {n} corners per block edge", timed(compiled, case, args.repeat),
                         timed(eager, case, args.repeat)))
    for points, channels, table in ((97_000, 1, 3_000_000), (49_000, 8, 3_000_000), (49_000, 16, 400_000)):
        base = torch.randint(0, table - 600, (points,))
        rows = base[:, None] + torch.tensor([0, 1, 8, 9, 64, 65, 72, 73])[None]
        w, grad = torch.rand(points, 8), torch.randn(points, channels)

        def scatter(kernel, rows=rows, w=w, grad=grad, table=table, channels=channels):  # noqa: ANN001, ANN202
            total, touched = torch.zeros(table, channels), torch.zeros(table, dtype=torch.bool)
            kernel(total, touched, rows, w, grad)
            return total, touched

        (a, fa), (b, fb) = scatter(gk.fast_scatter_corner_gradients), scatter(gk._scatter_eager)
        assert torch.allclose(a, b, atol=1e-5) and torch.equal(fa, fb)
        total, touched = torch.zeros(table, channels), torch.zeros(table, dtype=torch.bool)
        call = (total, touched, rows, w, grad)
        rows_out.append((f"backward scatter, {points:,} points x {channels} channels",
                         timed(gk.fast_scatter_corner_gradients, call, args.repeat),
                         timed(gk._scatter_eager, call, args.repeat)))
    for touched_rows, channels, table in ((200_000, 1, 3_000_000), (100_000, 8, 3_000_000), (60_000, 16, 400_000)):
        rows = torch.randperm(table)[:touched_rows].sort().values
        g = torch.randn(touched_rows, channels)
        consts = (0.9, torch.tensor(2.0), torch.tensor(0.05), 5.0)
        t1, m1 = torch.randn(table, channels), torch.randn(table, channels)
        t2, m2 = t1.clone(), m1.clone()
        gk.fast_adam_rows(t1, m1, rows, g, *consts)
        gk.adam_rows(t2, m2, rows, g, *consts)
        assert torch.allclose(t1, t2, atol=1e-5) and torch.allclose(m1, m2, atol=1e-5)
        call = (t1, m1, rows, g, *consts)
        rows_out.append((f"optimiser row step, {touched_rows:,} rows x {channels} channels",
                         timed(gk.fast_adam_rows, call, args.repeat), timed(gk.adam_rows, call, args.repeat)))
    print(f"torch threads {args.threads}; median of {args.repeat} calls; outputs checked equal")
    print(f"{'kernel':58s} {'compiled ms':>12s} {'eager ms':>9s} {'eager/compiled':>15s}")
    for name, c, e in rows_out:
        print(f"{name:58s} {c:12.2f} {e:9.2f} {e / c:15.2f}")
    if not gk.fast_corner_rows_weights.compiled:
        print("note: compiling failed or OPENNERF_COMPILE=0: both columns are eager")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
