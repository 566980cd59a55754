"""The probes behind docs/benchmarks.md, "Precision, exact evaluation and the GPU path".

    python benchmarks/precision_probe.py [--updates 30]

On one thread, denormals flushed: the fp32 and bf16 ``torch.mm`` rates (1024^3), whether the CPU
multiplies bf16 natively (d2t2.hardware), and a transformer update (batch 64, 64 wide, AdamW) of
the default policies - FrozenLake's K = 10 with 3 layers, Tailgate's K = 5 with 4 - in fp32 and
under bf16 autocast, at the K-step sample the stages train on and at the longer sample that
training on the whole receptive field would need (``n_layer * (K - 1) + 1 + K - 1`` steps, the
branch ``exact-cache-band``). Prints a table, writes benchmarks/results/precision_probe.json.
"""

from __future__ import annotations

import argparse
import contextlib
import time

import torch

from bench_output import write_result  # noqa: E402
from d2t2.hardware import native_bf16
from d2t2.nn.transformer import TrajectoryTransformer


def gemm_gflops(dtype, n: int = 1024, reps: int = 10) -> float:
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    for _ in range(3):
        a @ b
    start = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - start) / 1e9


def update_step(context: int, sample: int, layers: int, bf16: bool):
    """One AdamW update of a 64-wide transformer on a fixed batch of 64 samples (a function)."""
    torch.manual_seed(0)
    model = TrajectoryTransformer(16, 4, True, 1, True, context, 64, layers, 4, 0.1, 128)
    opt = torch.optim.AdamW(model.parameters(), 3e-4)
    b = 64
    obs, steps = torch.randn(b, sample, 16), torch.randint(0, 100, (b, sample))
    mask, cond = torch.ones(b, sample, dtype=torch.bool), torch.randn(b, sample, 1)
    actions = torch.randint(0, 4, (b, sample))

    def step():
        autocast = torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()
        with autocast:
            out = model(obs, steps, mask, actions, cond)
        loss = out.float().pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def updates_per_s(context: int, sample: int, layers: int, bf16: bool, updates: int) -> float:
    step = update_step(context, sample, layers, bf16)
    for _ in range(5):
        step()
    start = time.perf_counter()
    for _ in range(updates):
        step()
    return updates / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--updates", type=int, default=30)
    parser.add_argument(
        "--out", default=None, help="default benchmarks/results/precision_probe.json"
    )
    parser.add_argument("--quick", action="store_true", help="seconds: tiny sizes, nothing written")
    args = parser.parse_args()
    if args.quick:
        args.updates = 2
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    result = {
        "native_bf16": native_bf16("cpu"),
        "gemm_fp32_gflops": gemm_gflops(torch.float32),
        "gemm_bf16_gflops": gemm_gflops(torch.bfloat16),
        "rows": [],
    }
    print(f"native bf16: {result['native_bf16']}")
    print(
        f"mm 1024^3: fp32 {result['gemm_fp32_gflops']:.1f}, bf16 {result['gemm_bf16_gflops']:.1f} GFLOP/s"
    )
    print("| K | layers | sample steps | fp32 updates/s | bf16 updates/s |\n|---|---|---|---|---|")
    for context, layers in ((10, 3),) if args.quick else ((10, 3), (5, 4)):
        for sample in (context, layers * (context - 1) + 1 + context - 1):
            row = {"context": context, "layers": layers, "sample": sample}
            for name, bf16 in (("fp32", False), ("bf16", True)):
                row[name] = updates_per_s(context, sample, layers, bf16, args.updates)
            result["rows"].append(row)
            print(f"| {context} | {layers} | {sample} | {row['fp32']:.1f} | {row['bf16']:.1f} |")
    write_result(result, "precision_probe.json", args)


if __name__ == "__main__":
    main()
