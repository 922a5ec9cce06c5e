"""Forward + backward time of a top-2 sparse MoE as the number of experts grows (DESIGN.md §6).

Batch 256, input 64, expert hidden 64, output 64, k = 2. Columns, all measured in this process:

* ``sparse``: the scalable configuration, ``gate="product_key"`` (O(sqrt K) gate) with
  ``sparse_grad=True`` (expert gradients O(N k)), noisy gating, balancing loss in the backward;
* ``flat_topk``: Shazeer's flat noisy top-k gate (its gate is linear in K) with dense gradients;
* ``dense``: a dense mixture that runs every expert (softmax gate), skipped above ``--dense-max``.

Prints the table and the two goal ratios: sparse(K=4096) / sparse(K=8) <= 2.0 and
dense / sparse at K=512 >= 10.

Usage::

    python benchmarks/moe_scaling.py            # full table
    python benchmarks/moe_scaling.py --quick    # fewer repeats
"""

from __future__ import annotations

import warnings

import torch
from _common import make_parser, seconds_per_call, set_threads

from torchrl_options.modules import MixtureOfExperts


def time_fwd_bwd(moe: MixtureOfExperts, x: torch.Tensor, repeats: int, warmup: int = 3) -> float:
    """Median seconds of one forward + backward (balancing loss included)."""

    def step():
        y = moe(x)
        (y.pow(2).mean() + 0.01 * moe.balancing_loss()).backward()
        for p in moe.parameters():
            p.grad = None

    for _ in range(warmup):
        step()
    times = sorted(seconds_per_call(step) for _ in range(repeats))
    return times[len(times) // 2]  # the upper median of an even count


def main() -> None:
    parser = make_parser(__doc__, quick="7 repeats", full_doc=True)
    parser.add_argument("--experts", type=int, nargs="+", default=[8, 64, 512, 4096])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--width", type=int, default=64)
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument(
        "--dense-max", type=int, default=512, help="largest K for the dense mixture"
    )
    args = parser.parse_args()
    if args.quick:
        args.repeats = 7
    set_threads(args.threads)
    warnings.filterwarnings("ignore")
    x = torch.randn(args.batch, args.width)
    width = args.width
    rows = []
    for num_experts in args.experts:
        common = {"hidden_features": width}
        sparse = MixtureOfExperts(
            width, width, num_experts, args.k, gate="product_key", sparse_grad=True, **common
        )
        flat = MixtureOfExperts(width, width, num_experts, args.k, gate="topk", **common)
        t_sparse = time_fwd_bwd(sparse.train(), x, args.repeats)
        t_flat = time_fwd_bwd(flat.train(), x, args.repeats)
        t_dense = None
        if num_experts <= args.dense_max:
            dense = MixtureOfExperts(width, width, num_experts, None, **common)
            t_dense = time_fwd_bwd(dense.train(), x, max(3, args.repeats // 3))
        rows.append((num_experts, t_sparse, t_flat, t_dense))

    base = rows[0][1]
    print(
        f"top-{args.k} MoE forward+backward, batch {args.batch}, in/hidden/out {width}, {args.threads} thread(s)"
    )
    print(
        f"{'K':>6} | {'sparse ms':>10} | {'vs K=' + str(rows[0][0]):>8} | {'flat_topk ms':>12} | {'dense ms':>9} | {'dense/sparse':>12}"
    )
    print("-" * 72)
    for num_experts, t_sparse, t_flat, t_dense in rows:
        dense_ms = f"{t_dense * 1e3:9.2f}" if t_dense is not None else f"{'skipped':>9}"
        dense_ratio = f"{t_dense / t_sparse:11.1f}x" if t_dense is not None else f"{'-':>12}"
        print(
            f"{num_experts:>6} | {t_sparse * 1e3:10.2f} | {t_sparse / base:7.2f}x | {t_flat * 1e3:12.2f} | {dense_ms} | {dense_ratio}"
        )
    by_k = {r[0]: r for r in rows}
    if 4096 in by_k and 8 in by_k:
        ratio = by_k[4096][1] / by_k[8][1]
        print(
            f"goal sparse(K=4096)/sparse(K=8) <= 2.0: {ratio:.2f} -> {'PASS' if ratio <= 2.0 else 'FAIL'}"
        )
    if 512 in by_k and by_k[512][3] is not None:
        ratio = by_k[512][3] / by_k[512][1]
        print(
            f"goal dense/sparse at K=512 >= 10: {ratio:.1f} -> {'PASS' if ratio >= 10 else 'FAIL'}"
        )


if __name__ == "__main__":
    main()
