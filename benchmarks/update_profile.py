"""Per stage: the time of one training update against the GEMM time of the same update (issue 28;
docs/benchmarks.md, "Per-update cost").

    python benchmarks/update_profile.py [EXPERIMENT ...] [--updates 200] [--warmup 20]
        [--set KEY=VALUE ...] [--out FILE] [--quick] [--json]

For each experiment (default: ``frozenlake-d2t2-steer-n`` and ``tailgate-d2t2-steer-n``), one
``run_pipeline`` on fresh folders at the experiment's own settings (``--set`` overrides them), every
stage trained for ``warmup + updates + 2`` updates inside its real ``lightning.Trainer.fit``:

* **time per update**: wall time of the ``updates`` steps after ``warmup`` (Lightning's loop, the
  data loader, logging and the optimiser included), timed by a callback;
* **FLOPs per update**: ``torch.utils.flop_counter.FlopCounterMode`` over the next two steps
  (forward and backward matrix products and attention; elementwise work counts zero);
* **GEMM time per update**: every matrix product those two steps executed (``mm``, ``addmm``,
  ``bmm``, ``baddbmm``, and attention as the ``bmm`` pairs it is made of), recorded with its
  shapes and dtype and replayed alone on random tensors: what the update's FLOPs cost at this
  machine's GEMM rate *at the stage's own shapes* (small matrices run far below the big-GEMM
  rate, which is printed for reference).

``update / GEMM`` is the time per update over that GEMM time: 1.0 would mean nothing but the
matrix products costs anything. Every figure is one process on one torch thread, denormals
flushed, as the pipeline trains. Prints a table, writes ``benchmarks/results/update_profile.json``
(or ``--out``), and with ``--json`` prints the JSON as its last line. ``--quick`` (a test runs
it): gambling's smoke-sized data, 3 timed updates, one replay.

To compare another checkout (before / after a change), put its sources first:
``PYTHONPATH=/path/to/checkout/src python benchmarks/update_profile.py``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_output import write_result  # noqa: E402
from profile_run import fresh_home  # noqa: E402

STAGES = ("value", "guidance", "latent", "policy")
aten = torch.ops.aten
MATMULS = {aten.mm.default, aten.addmm.default, aten.bmm.default, aten.baddbmm.default}
#: attention kernels: (forward?, how their q/k/v arguments are laid out)
ATTENTION = {
    getattr(aten, name).default: forward
    for name, forward in (
        ("_scaled_dot_product_flash_attention_for_cpu", True),
        ("_scaled_dot_product_flash_attention_for_cpu_backward", False),
        ("_scaled_dot_product_efficient_attention", True),
        ("_scaled_dot_product_efficient_attention_backward", False),
        ("_scaled_dot_product_flash_attention", True),
        ("_scaled_dot_product_flash_attention_backward", False),
    )
    if hasattr(aten, name)
}


class GemmRecorder(TorchDispatchMode):
    """Records (kind, operand shapes, dtype) of every matrix product and attention call."""

    def __init__(self):
        super().__init__()
        self.calls: list[tuple[str, tuple, str]] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in MATMULS:
            a, b = (
                (args[1], args[2])
                if func in (aten.addmm.default, aten.baddbmm.default)
                else args[:2]
            )
            kind = "mm" if a.dim() == 2 else "bmm"
            self.calls.append((kind, (tuple(a.shape), tuple(b.shape)), str(a.dtype)))
        elif func in ATTENTION:
            # forward (q, k, v, ...); backward (grad_out, q, k, v, ...): (B, H, L, E) each
            q, k = (args[0], args[1]) if ATTENTION[func] else (args[1], args[2])
            B, H, L, E = q.shape
            S = k.shape[2]
            bmms = [((B * H, L, E), (B * H, E, S)), ((B * H, L, S), (B * H, S, E))]
            # backward: dP = dO V^T, dV = P^T dO, dQ = dS K, dK = dS^T Q
            if not ATTENTION[func]:
                bmms = [
                    ((B * H, L, E), (B * H, E, S)),
                    ((B * H, S, L), (B * H, L, E)),
                    ((B * H, L, S), (B * H, S, E)),
                    ((B * H, S, L), (B * H, L, E)),
                ]
            for shapes in bmms:
                self.calls.append(("bmm", shapes, str(q.dtype)))
        return func(*args, **kwargs)


def replay_seconds(calls, reps: int) -> float:
    """Seconds the recorded matrix products take alone (the mean over ``reps`` replays)."""
    operands = []
    for kind, (a_shape, b_shape), dtype in calls:
        dt = getattr(torch, dtype.split(".")[-1])
        operands.append((kind, torch.randn(a_shape, dtype=dt), torch.randn(b_shape, dtype=dt)))

    def once():
        for kind, a, b in operands:
            torch.mm(a, b) if kind == "mm" else torch.bmm(a, b)

    once()
    start = time.perf_counter()
    for _ in range(reps):
        once()
    return (time.perf_counter() - start) / reps


def gemm_rate_gflops(n: int = 1024, reps: int = 5) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    start = time.perf_counter()
    for _ in range(reps):
        torch.mm(a, b)
    return 2 * n**3 * reps / (time.perf_counter() - start) / 1e9


class StageMeter:
    """A Lightning callback: times ``updates`` steps after ``warmup``, then counts FLOPs and
    records the matrix products of the next ``counted`` steps."""

    def __init__(self, warmup: int, updates: int, counted: int = 2):
        from lightning.pytorch.callbacks import Callback

        meter = self

        class _Hooks(Callback):
            def on_train_batch_start(self, trainer, module, batch, batch_idx):
                meter.start_batch()

            def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
                meter.end_batch()

        self.callback = _Hooks()
        self.warmup, self.updates, self.counted = warmup, updates, counted
        self.batches = 0
        self.started = self.seconds = None
        self.flops = FlopCounterMode(display=False)
        self.recorder = GemmRecorder()

    def start_batch(self):
        if self.batches == self.warmup:
            self.started = time.perf_counter()
        if self.batches == self.warmup + self.updates:
            self.flops.__enter__()
            self.recorder.__enter__()

    def end_batch(self):
        self.batches += 1
        if self.batches == self.warmup + self.updates:
            self.seconds = (time.perf_counter() - self.started) / self.updates
        if self.batches == self.warmup + self.updates + self.counted:
            self.recorder.__exit__(None, None, None)
            self.flops.__exit__(None, None, None)


def profile_experiment(experiment: str, args) -> dict:
    import lightning as L

    from d2t2.config.load import parse_overrides
    from d2t2.pipeline import run_pipeline

    steps = args.warmup + args.updates + 2
    overrides = {f"stages.{s}.trainer.max_steps": steps for s in STAGES}
    overrides.update(parse_overrides(args.set))
    meters: dict[str, StageMeter] = {}
    original_fit = L.Trainer.fit

    def metered_fit(trainer, module, *a, **kw):
        meter = StageMeter(args.warmup, args.updates)
        meters[type(module).__name__] = meter
        trainer.callbacks.append(meter.callback)
        return original_fit(trainer, module, *a, **kw)

    L.Trainer.fit = metered_fit
    try:
        with fresh_home():
            result = run_pipeline(
                experiment,
                overrides,
                smoke=args.quick,
                progress=False,
                evaluate=False,
                register=False,
            )
    finally:
        L.Trainer.fit = original_fit
    rows = {}
    for name, meter in meters.items():
        if meter.seconds is None:
            continue  # a stage with fewer batches than asked (a cached one never fits)
        calls = meter.recorder.calls
        flops = meter.flops.get_total_flops() / meter.counted
        gemm = replay_seconds(calls, args.replays) / meter.counted
        rows[name] = {
            "ms_per_update": 1e3 * meter.seconds,
            "updates_per_s": 1.0 / meter.seconds,
            "gflop_per_update": flops / 1e9,
            "achieved_gflops": flops / meter.seconds / 1e9,
            "gemm_ms_per_update": 1e3 * gemm,
            "gemm_gflops_at_shapes": flops / gemm / 1e9 if gemm > 0 else math.nan,
            "update_over_gemm": meter.seconds / gemm if gemm > 0 else math.nan,
            "gemm_calls_per_update": len(calls) / meter.counted,
            "dtypes": sorted({c[2] for c in calls}),
        }
    return {
        "precision": result.config.precision,
        "stage_trainer_precision": {
            n: s.trainer.precision for n, s in result.config.stages.items()
        },
        "stages": rows,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("experiments", nargs="*")
    parser.add_argument("--updates", type=int, default=200)
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--replays", type=int, default=5, help="replays of the recorded GEMMs")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--out", default=None, help="the JSON file (default: see above)")
    parser.add_argument("--quick", action="store_true", help="seconds: tiny data, 3 updates")
    parser.add_argument("--json", action="store_true", help="print the JSON as the last line")
    args = parser.parse_args()
    if args.quick:
        args.updates, args.warmup, args.replays = 3, 1, 1
        args.experiments = args.experiments or ["gambling-d2t2-steer-n"]
    experiments = args.experiments or ["frozenlake-d2t2-steer-n", "tailgate-d2t2-steer-n"]
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    out = {
        "torch": torch.__version__,
        "cpus": os.cpu_count(),
        "load_before": os.getloadavg()[0],
        "gemm_1024_fp32_gflops": gemm_rate_gflops(),
        "updates_timed": args.updates,
        "overrides": args.set,
        "experiments": {},
    }
    for experiment in experiments:
        out["experiments"][experiment] = profile_experiment(experiment, args)
    out["gemm_1024_fp32_gflops_after"] = gemm_rate_gflops()
    print(
        f"fp32 GEMM 1024^3: {out['gemm_1024_fp32_gflops']:.0f} GFLOP/s before, "
        f"{out['gemm_1024_fp32_gflops_after']:.0f} after (load {out['load_before']:.2f})\n"
    )
    print(
        "| experiment | stage | precision | ms/update | GFLOP/update | achieved GFLOP/s "
        "| GEMM ms/update | GEMM GFLOP/s at its shapes | update / GEMM |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for experiment, exp in out["experiments"].items():
        for stage, r in exp["stages"].items():
            print(
                f"| {experiment} | {stage} | {','.join(d.split('.')[-1] for d in r['dtypes'])} "
                f"| {r['ms_per_update']:.2f} | {r['gflop_per_update']:.3f} "
                f"| {r['achieved_gflops']:.1f} | {r['gemm_ms_per_update']:.2f} "
                f"| {r['gemm_gflops_at_shapes']:.1f} | {r['update_over_gemm']:.2f}x |"
            )
    write_result(out, "update_profile.json", args)


if __name__ == "__main__":
    main()
