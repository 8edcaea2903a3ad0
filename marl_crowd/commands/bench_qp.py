"""Benchmark marl_crowd.safety.qp.solve_qp: µs per QP, forward and forward+backward, its three backends and qpth.

Instances are the project's problem class (n = 2): a regular polygon inscribed in the speed disc
|u| ≤ 1.5 as hard rows (4-gon for m = 7, 32-gon for m = 35), three random barrier rows (some
active, about a tenth of the QPs infeasible) and the box |u_i| ≤ 1.5. Timings are the best of
``--repeats`` calls after a warm-up call (which also compiles the numba kernels), float64, the whole
call including validation and torch↔numpy conversion. The data live on ``--device``: ``torch``
solves there, ``active_set`` and ``piqp`` copy to the CPU and back (timings synchronise the
device). qpth (``pip install qpth``, the ``bench`` extra) gets the same QP with the box as extra
rows; its columns are skipped when it is missing and above ``QPTH_MAX_BATCH``.

    python scripts/bench_qp.py [--device cpu] [--batch-sizes 1 256 4096 65536] [--rows 7 35] [--repeats 5]
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import torch

from marl_crowd.cli import available_device, make_parser, positive_int
from marl_crowd.safety.qp import solve_qp

V_MAX = 1.5
BARRIER_ROWS = 3
TIME_BUDGET_S = 20.0  # per cell: slow solvers get fewer repeats
QPTH_MAX_BATCH = 4096  # qpth at 65,536 QPs of 35 rows would take minutes per call


def instances(
    batch: int, rows: int, seed: int = 0, device: str = "cpu"
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``u_nom (B, 2)``, ``G (B, rows, 2)``, ``h (B, rows)`` on ``device``; the first ``rows − 3`` rows are hard."""
    gen = torch.Generator().manual_seed(seed)
    sides = rows - BARRIER_ROWS
    ang = torch.arange(sides, dtype=torch.float64) * 2 * math.pi / sides
    poly = torch.stack([torch.cos(ang), torch.sin(ang)], 1).expand(batch, sides, 2)
    h_poly = torch.full((batch, sides), V_MAX * math.cos(math.pi / sides), dtype=torch.float64)
    G_bar = torch.randn(batch, BARRIER_ROWS, 2, generator=gen, dtype=torch.float64)
    h_bar = torch.randn(batch, BARRIER_ROWS, generator=gen, dtype=torch.float64) * 0.5 + 0.3
    u_nom = torch.randn(batch, 2, generator=gen, dtype=torch.float64) * V_MAX
    G, h = torch.cat([poly, G_bar], 1).contiguous(), torch.cat([h_poly, h_bar], 1).contiguous()
    return u_nom.to(device), G.to(device), h.to(device)


def ours(solver: str) -> Callable:
    def solve(u_nom, G, h, lb, ub):
        return solve_qp(u_nom, G, h, lb, ub, solver=solver, hard_rows=G.shape[1] - BARRIER_ROWS)

    return solve


def qpth_solver() -> Callable | None:
    try:
        from qpth.qp import QPFunction
    except ImportError:
        return None

    def solve(u_nom, G, h, lb, ub):
        B, n = u_nom.shape
        eye = torch.eye(n, dtype=u_nom.dtype, device=u_nom.device).expand(B, n, n)
        G_box = torch.cat([G, eye, -eye], 1)
        h_box = torch.cat([h, ub.expand(B, n), -lb.expand(B, n)], 1)
        empty = torch.empty(0, dtype=u_nom.dtype, device=u_nom.device)
        return QPFunction(verbose=-1)(eye, -u_nom, G_box, h_box, empty, empty)

    return solve


def best_time(fn: Callable[[], None], repeats: int, device: str) -> float:
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    fn()  # warm-up (and JIT compilation)
    sync()
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < repeats and (not times or time.perf_counter() - start < TIME_BUDGET_S):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return min(times)


def measure(solve: Callable, batch: int, rows: int, repeats: int, device: str) -> tuple[float, float]:
    """µs per QP for the forward (no autograd) and for forward + backward."""
    u_nom, G, h = instances(batch, rows, device=device)
    lb = torch.full((2,), -V_MAX, dtype=torch.float64, device=device)
    ub = -lb
    weights = torch.randn(batch, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64).to(device)

    def forward() -> None:
        with torch.no_grad():
            solve(u_nom, G, h, lb, ub)

    def forward_backward() -> None:
        inputs = [t.clone().requires_grad_() for t in (u_nom, G, h)]
        (solve(*inputs, lb, ub) * weights).sum().backward()

    return best_time(forward, repeats, device) / batch * 1e6, best_time(forward_backward, repeats, device) / batch * 1e6


def main(argv: list[str] | None = None) -> None:
    parser = make_parser(__doc__, world_options=False)
    parser.add_argument("--device", type=available_device, default="cpu", help="where the data live (e.g. cuda)")
    parser.add_argument("--batch-sizes", type=positive_int, nargs="+", default=[1, 256, 4096, 65536])
    parser.add_argument("--rows", type=int, nargs="+", default=[7, 35])
    parser.add_argument("--repeats", type=positive_int, default=5)
    args = parser.parse_args(argv)
    if min(args.rows) <= BARRIER_ROWS + 2:
        parser.error(f"--rows must exceed {BARRIER_ROWS + 2} (a polygon of ≥ 3 sides plus {BARRIER_ROWS} barrier rows)")

    solvers: dict[str, Callable] = {name: ours(name) for name in ("active_set", "piqp", "torch")}
    qpth = qpth_solver()
    if qpth is None:
        print("note: qpth is not installed (pip install qpth); its columns are skipped")
    else:
        solvers["qpth"] = qpth

    device = torch.device(args.device)
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(f"device {device} ({where}), torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"µs per QP (n = 2, float64, best of {args.repeats})")
    header = f"{'B':>6} {'m':>4} " + " ".join(f"{name + ' fwd':>14} {name + ' f+b':>14}" for name in solvers)
    print(header)
    print("-" * len(header))
    for rows in args.rows:
        for batch in args.batch_sizes:
            cells = []
            for name, solve in solvers.items():
                if name == "qpth" and batch > QPTH_MAX_BATCH:
                    cells.append(f"{'-':>14} {'-':>14}")
                    continue
                fwd, fwd_bwd = measure(solve, batch, rows, args.repeats, args.device)
                cells.append(f"{fwd:14.2f} {fwd_bwd:14.2f}")
            print(f"{batch:>6} {rows:>4} " + " ".join(cells), flush=True)
    for rows in args.rows:
        lb = torch.full((2,), -V_MAX, dtype=torch.float64, device=args.device)
        _, info = solve_qp(
            *instances(4096, rows, device=args.device), lb, -lb, hard_rows=rows - BARRIER_ROWS, return_info=True
        )
        print(
            f"m = {rows}: {float(info.infeasible.double().mean()):.1%} of the QPs infeasible (relaxed), "
            f"{float(info.active.sum(1).double().mean()):.2f} active rows on average"
        )
