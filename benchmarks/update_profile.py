"""Where one training update of FrozenLake's policy size spends its time (docs/benchmarks.md,
"Threads and per-run overhead").

    python benchmarks/update_profile.py [--updates 10]

The fp32 update of ``precision_probe.update_step`` (batch 64, K = 10, 64 wide, 3 layers,
dropout 0.1, AdamW) on one thread, denormals flushed, under ``torch.profiler``: each op's share
of the self CPU time. Then the cost of dropout's mask against a multiply on a 64 x 30 x 256
activation (the MLP's hidden width). Prints both, writes benchmarks/results/update_profile.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.profiler import ProfilerActivity, profile

from precision_probe import update_step


def ms_per_call(fn, calls: int = 200) -> float:
    for _ in range(5):
        fn()
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--updates", type=int, default=10)
    parser.add_argument("--out", default="benchmarks/results/update_profile.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    step = update_step(10, 10, 3, bf16=False)
    for _ in range(5):
        step()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(args.updates):
            step()
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    shares = sorted(
        ((e.key, e.self_cpu_time_total / total) for e in events), key=lambda kv: -kv[1]
    )[:12]
    print("| op | share of self CPU time |\n|---|---|")
    for key, share in shares:
        print(f"| `{key}` | {share:.1%} |")
    x = torch.randn(64, 30, 256)
    ops = {
        "dropout(p=0.1)": ms_per_call(lambda: F.dropout(x, 0.1, True)),
        "bernoulli_ mask": ms_per_call(lambda: torch.empty_like(x).bernoulli_(0.9)),
        "rand_like": ms_per_call(lambda: torch.rand_like(x)),
        "multiply": ms_per_call(lambda: x * x),
    }
    print("\n" + ", ".join(f"{k} {v:.2f} ms" for k, v in ops.items()))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"shares": dict(shares), "ops_ms": ops}, indent=2) + "\n")


if __name__ == "__main__":
    main()
