"""Policy-stage training throughput against d3rlpy's DecisionTransformer (issue 4's benchmark).

    python benchmarks/train_speed.py [--threads 1,2] [--updates 100] [--repeats 3] [--json]

Data: synthetic Hopper-sized random data (11-dim N(0, 1) observations, 3-dim U(-1, 1) actions,
N(0, 1) rewards), 100 episodes of 1000 steps (100k steps), the same arrays for both sides.
Model: embed 128, 3 layers, 1 head, dropout 0.1, GELU MLP, context k = 20 (60 tokens),
batch 64, AdamW (weight decay 1e-4, gradient-norm clip 0.25), return-to-go conditioning.
d3rlpy is configured like its own DT reproduction script (``VectorEncoderFactory([128],
exclude_last_activation=True)``, AdamW + clip 0.25, standardised observations) with
``activation_type="gelu"`` so both models are the same size.

Variants, timed in one process, interleaved (every repeat runs every variant once, in a
rotating order) under the same torch thread count, denormals flushed for all:

* ``d2t2 fit``: the real thing, a fresh ``lightning.Trainer(max_steps=warmup + updates,
  logger=False, enable_checkpointing=False, enable_progress_bar=False)`` fitting
  ``PolicyStage(conditioning="rtg")`` on ``TrajectoryDataModule.from_trajectories``; a callback
  times the ``updates`` steps after ``warmup`` steps (data loading, forward, backward, clipping,
  optimiser, metrics and Lightning bookkeeping included); ``fit wall`` also counts the Trainer's
  setup and the warm-up steps.
* ``d2t2 bare``: the same module, data loader and optimiser in a plain loop (forward, masked MSE,
  backward, clip, AdamW + scheduler step; no Lightning, no metrics): what Lightning costs.
* ``d3rlpy``: ``dataset.sample_trajectory_batch`` + ``DecisionTransformer.update``, the body of
  d3rlpy's own ``fit`` loop, after a warm-up ``fit``.

The median over repeats is reported, per wall second and per CPU second of this process (the
latter is what the work costs when other jobs compete for the cores; with one thread it leaves
out the time spent waiting for a core). MFU = achieved FLOP/s / fp32 GEMM FLOP/s, the GEMM rate
being a 2048^3 ``torch.mm`` timed in the same process at the same thread count before every
repeat (median). FLOPs per window are the *executed* matrix-product FLOPs, counted with
``torch.utils.flop_counter.FlopCounterMode`` over one forward + backward of a batch (elementwise
ops, LayerNorm, dropout and the optimiser count zero), next to the analytic
``6 * N * T + 12 * n_layer * T^2 * C`` (N = matmul parameters, 12 C^2 per block + head;
T = 3k tokens; C = embed; the second term is QK^T and AV). d2t2 executes fewer FLOPs than
d3rlpy for the same model: its last block only computes the state tokens the loss reads (see
``analytic_flops_per_window``). Results go to ``benchmarks/results/train_speed.json``;
``--json`` prints that JSON as the last line. ``os.getloadavg()`` is recorded before each
timing: the CI machine kind has 2 cores that other jobs share.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import time
import warnings

import numpy as np

from bench_output import write_result  # noqa: E402


def synthetic_arrays(steps: int, episode_length: int, obs_dim: int, act_dim: int) -> dict:
    rng = np.random.default_rng(0)
    ends = np.zeros(steps, dtype=bool)
    ends[episode_length - 1 :: episode_length] = True
    ends[-1] = True
    obs = rng.standard_normal((steps, obs_dim), dtype=np.float32)
    return {
        "observations": obs,
        "next_observations": np.roll(obs, -1, axis=0),
        "actions": rng.uniform(-1, 1, (steps, act_dim)).astype(np.float32),
        "rewards": rng.standard_normal(steps, dtype=np.float32),
        "ends": ends,
    }


def gemm_gflops(
    torch, n: int = 2048, reps: int = 3, dtype=None, device: str = "cpu"
) -> tuple[float, float]:
    """``torch.mm`` of two n x n matrices (fp32 unless ``dtype``): (GFLOP per wall s, GFLOP per
    CPU s), best of ``reps``."""
    dtype = dtype or torch.float32
    a = torch.randn(n, n, dtype=dtype, device=device)
    b = torch.randn(n, n, dtype=dtype, device=device)
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    torch.mm(a, b)  # warm-up
    sync()
    walls, cpus = [], []
    for _ in range(reps):
        w0, c0 = clocks()
        torch.mm(a, b)
        sync()
        w1, c1 = clocks()
        walls.append(w1 - w0)
        cpus.append(c1 - c0)
    return 2 * n**3 / min(walls) / 1e9, 2 * n**3 / min(cpus) / 1e9


def analytic_flops_per_window(
    embed: int, layers: int, context: int, act_dim: int, pruned: bool
) -> float:
    """Matmul FLOPs of one window's forward + backward: 6 * (matmul params) * tokens plus
    attention 12 * n_layer * T^2 * C (QK^T and AV are 4 T^2 C forward, x3 with backward).
    ``pruned``: d2t2's last block computes queries, output projection and MLP for the K state
    tokens only (keys/values for all T = 3K tokens): 2 C^2 params over T tokens, 10 C^2 over K."""
    C, T, K = embed, 3 * context, context
    if not pruned:
        return 6 * T * (layers * 12 * C**2 + C * act_dim) + 12 * layers * T**2 * C
    full = layers - 1
    blocks = 6 * T * (full * 12 * C**2 + 2 * C**2) + 6 * K * (10 * C**2 + C * act_dim)
    return blocks + 12 * full * T**2 * C + 12 * K * T * C


class Ours:
    """PolicyStage through Lightning (``fit``) or a plain loop (``bare``)."""

    def __init__(self, args, arrays) -> None:
        import gymnasium as gym

        from d2t2.data import build_trajectories
        from d2t2.data.datamodule import TrajectoryDataModule

        ends = arrays["ends"]
        store = build_trajectories(
            observations=arrays["observations"],
            next_observations=arrays["next_observations"],
            actions=arrays["actions"],
            rewards=arrays["rewards"],
            terminations=np.zeros_like(ends),
            truncations=ends,
            episode_starts=np.concatenate(([0], np.flatnonzero(ends) + 1)),
            observation_space=gym.spaces.Box(-np.inf, np.inf, (args.obs_dim,), np.float32),
            action_space=gym.spaces.Box(-1, 1, (args.act_dim,), np.float32),
            source="synthetic",
        )
        self.args = args
        self.dm = TrajectoryDataModule.from_trajectories(
            store,
            context_length=args.context,
            batch_size=args.batch_size,
            batches_per_epoch=10 * (args.warmup + args.updates),
            val_fraction=0.0,
            seed=0,
        )
        self.module = self._new_module()
        self._bare_state = None

    def _new_module(self):
        from d2t2.stages.policy import PolicyStage

        a = self.args
        return PolicyStage(
            obs_dim=a.obs_dim,
            action_dim=a.act_dim,
            discrete_actions=False,
            conditioning="rtg",
            context_length=a.context,
            n_embd=a.embed,
            n_layer=a.layers,
            n_head=a.heads,
            dropout=0.1,
            max_timestep=a.episode_length,
            lr=1e-4,
            weight_decay=1e-4,
            warmup_steps=1000,
            grad_clip=0.25,
        )

    def fit(self) -> tuple[tuple[float, float], float]:
        """((wall s, CPU s) of the timed updates, whole fit wall seconds)."""
        import lightning as L

        warmup, updates = self.args.warmup, self.args.updates
        marks: dict[int, tuple[float, float]] = {}

        class Timer(L.Callback):
            def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
                if batch_idx in (warmup - 1, warmup + updates - 1):
                    marks[batch_idx] = clocks()

        trainer = L.Trainer(
            accelerator="gpu" if self.args.device == "cuda" else "cpu",
            devices=1,
            precision="bf16-mixed" if self.args.precision == "bf16" else "32-true",
            max_steps=warmup + updates,
            logger=False,
            enable_checkpointing=False,
            enable_progress_bar=False,
            enable_model_summary=False,
            num_sanity_val_steps=0,
            callbacks=[Timer()],
        )
        start = time.perf_counter()
        trainer.fit(self.module, datamodule=self.dm)
        wall = time.perf_counter() - start
        (w0, c0), (w1, c1) = marks[warmup - 1], marks[warmup + updates - 1]
        return (w1 - w0, c1 - c0), wall

    def _bare_setup(self):
        import torch

        if self._bare_state is None:
            module = self._new_module()
            module.set_normalization(*self.dm.observation_stats(), self.dm.return_scale())
            module.to(self.args.device).train()
            opt = module.configure_optimizers()
            self._bare_state = (
                module,
                opt["optimizer"],
                opt["lr_scheduler"]["scheduler"],
                iter(_forever(self.dm.train_dataloader)),
            )
            self._bare_step()  # first step builds the derived columns
        return torch

    def _bare_step(self):
        import torch

        from d2t2.stages.common import masked_mean

        module, optimizer, scheduler, batches = self._bare_state
        device = self.args.device
        batch = {k: v.to(device, non_blocking=True) for k, v in next(batches).items()}
        with torch.autocast(device, torch.bfloat16, enabled=self.args.precision == "bf16"):
            out, _ = module(batch)
        per_step = ((out.float() - batch["actions"].reshape(out.shape)) ** 2).mean(-1)
        loss = masked_mean(per_step, batch["mask"])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(module.parameters(), 0.25)
        optimizer.step()
        scheduler.step()

    def bare(self) -> tuple[float, float]:
        self._bare_setup()
        for _ in range(self.args.warmup):
            self._bare_step()
        return timed(self._bare_step, self.args.updates)

    def flops_per_window(self) -> float:
        from torch.utils.flop_counter import FlopCounterMode

        from d2t2.stages.common import masked_mean

        torch = self._bare_setup()
        module, _, _, batches = self._bare_state
        batch = {k: v.to(self.args.device) for k, v in next(batches).items()}
        with FlopCounterMode(display=False) as counter:
            out, _ = module(batch)
            per_step = ((out - batch["actions"].reshape(out.shape)) ** 2).mean(-1)
            masked_mean(per_step, batch["mask"]).backward()
        module.zero_grad(set_to_none=True)
        del torch
        return counter.get_total_flops() / self.args.batch_size


def clocks() -> tuple[float, float]:
    """(wall, this process's CPU time): CPU time is what the work cost when other jobs
    compete for the cores (with one thread it excludes the time spent waiting for a core)."""
    return time.perf_counter(), time.process_time()


def timed(step, n: int) -> tuple[float, float]:
    """(wall s, CPU s) of n calls of step."""
    w0, c0 = clocks()
    for _ in range(n):
        step()
    w1, c1 = clocks()
    return w1 - w0, c1 - c0


def _forever(make_loader):
    while True:
        yield from make_loader()


class D3rlpy:
    def __init__(self, args, arrays) -> None:
        import d3rlpy
        from d3rlpy.logging import NoopAdapterFactory

        self.args = args
        self.dataset = d3rlpy.dataset.MDPDataset(
            observations=arrays["observations"],
            actions=arrays["actions"],
            rewards=arrays["rewards"],
            terminals=np.zeros(len(arrays["ends"]), dtype=np.float32),
            timeouts=arrays["ends"].astype(np.float32),
        )
        self.dt = d3rlpy.algos.DecisionTransformerConfig(
            batch_size=args.batch_size,
            learning_rate=1e-4,
            optim_factory=d3rlpy.optimizers.AdamWFactory(weight_decay=1e-4, clip_grad_norm=0.25),
            encoder_factory=d3rlpy.models.VectorEncoderFactory(
                [args.embed], exclude_last_activation=True
            ),
            observation_scaler=d3rlpy.preprocessing.StandardObservationScaler(),
            reward_scaler=d3rlpy.preprocessing.MultiplyRewardScaler(0.001),
            position_encoding_type=d3rlpy.PositionEncodingType.SIMPLE,
            context_size=args.context,
            num_heads=args.heads,
            num_layers=args.layers,
            max_timestep=args.episode_length,
            activation_type="gelu",
        ).create(device=f"{args.device}:0")  # d3rlpy trains in fp32 (it has no bf16 switch)
        # Builds the scalers and the model, and warms up.
        self.dt.fit(
            self.dataset,
            n_steps=args.warmup,
            n_steps_per_epoch=args.warmup,
            logger_adapter=NoopAdapterFactory(),
            show_progress=False,
            save_interval=10**9,
        )

    def _step(self) -> None:
        a = self.args
        batch = self.dataset.sample_trajectory_batch(a.batch_size, length=a.context)
        self.dt.update(batch)

    def run(self) -> tuple[float, float]:
        for _ in range(self.args.warmup):
            self._step()
        return timed(self._step, self.args.updates)

    def flops_per_window(self) -> float:
        from torch.utils.flop_counter import FlopCounterMode

        a = self.args
        batch = self.dataset.sample_trajectory_batch(a.batch_size, length=a.context)
        with FlopCounterMode(display=False) as counter:
            self.dt.update(batch)  # forward + backward + AdamW (only products are counted)
        return counter.get_total_flops() / a.batch_size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--episode-length", type=int, default=1000)
    parser.add_argument("--obs-dim", type=int, default=11)
    parser.add_argument("--act-dim", type=int, default=3)
    parser.add_argument("--context", type=int, default=20)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--embed", type=int, default=128)
    parser.add_argument("--layers", type=int, default=3)
    parser.add_argument("--heads", type=int, default=1)
    parser.add_argument("--updates", type=int, default=100, help="timed updates per repeat")
    parser.add_argument("--warmup", type=int, default=10, help="untimed updates per repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", default="1,2", help="comma-separated torch thread counts")
    parser.add_argument("--no-d3rlpy", action="store_true", help="skip the d3rlpy side")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument(
        "--precision",
        choices=("auto", "fp32", "bf16"),
        default="auto",
        help="d2t2's side (auto: bf16 where the hardware has it, d2t2.hardware)",
    )
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--out", default=None, help="default benchmarks/results/train_speed.json")
    parser.add_argument(
        "--quick",
        action="store_true",
        help="seconds: a tiny model, 3 updates, one thread, nothing written (d3rlpy if installed)",
    )
    args = parser.parse_args()
    if args.quick:
        args.steps, args.episode_length, args.context = 2000, 100, 4
        args.embed, args.layers, args.updates, args.warmup, args.repeats = 16, 1, 3, 2, 1
        args.threads = "1"
        args.no_d3rlpy = args.no_d3rlpy or importlib.util.find_spec("d3rlpy") is None

    import logging

    import torch

    from d2t2.hardware import resolve_precision

    args.precision = resolve_precision(args.precision, "cuda" if args.device == "cuda" else "cpu")
    print(f"device {args.device}, d2t2 precision {args.precision}", flush=True)

    warnings.filterwarnings("ignore")
    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)
    torch.set_flush_denormal(True)  # both sides (the stages also set it in on_fit_start)
    torch.manual_seed(0)
    if not args.no_d3rlpy:
        import d3rlpy  # noqa: F401  (fail early when the bench extra is missing)
        import structlog

        structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))

    arrays = synthetic_arrays(args.steps, args.episode_length, args.obs_dim, args.act_dim)
    thread_counts = [int(t) for t in args.threads.split(",")]
    torch.set_num_threads(thread_counts[0])
    ours = Ours(args, arrays)
    theirs = None if args.no_d3rlpy else D3rlpy(args, arrays)

    variants = {"d2t2 fit": ours.fit, "d2t2 bare": ours.bare}
    if theirs is not None:
        variants["d3rlpy"] = theirs.run
    names = list(variants)
    walls: dict[tuple[int, str], list[float]] = {}  # updates per wall second
    cpus: dict[tuple[int, str], list[float]] = {}  # updates per CPU second of this process
    fit_walls: dict[int, list[float]] = {}
    gemm: dict[int, list[tuple[float, float]]] = {}
    gemm_bf16: dict[int, list[tuple[float, float]]] = {}
    loads: list[list[float]] = []
    for rep in range(args.repeats):
        for threads in thread_counts:
            torch.set_num_threads(threads)
            loads.append(list(os.getloadavg()))
            gemm.setdefault(threads, []).append(gemm_gflops(torch, device=args.device))
            gemm_bf16.setdefault(threads, []).append(
                gemm_gflops(torch, dtype=torch.bfloat16, device=args.device)
            )
            order = names[rep % len(names) :] + names[: rep % len(names)]
            for name in order:
                value = variants[name]()
                if name == "d2t2 fit":
                    value, wall = value
                    fit_walls.setdefault(threads, []).append(wall)
                walls.setdefault((threads, name), []).append(args.updates / value[0])
                cpus.setdefault((threads, name), []).append(args.updates / value[1])
                print(
                    f"  repeat {rep + 1} threads {threads} {name:<10} "
                    f"{args.updates / value[0]:6.2f} updates/s wall, "
                    f"{args.updates / value[1]:6.2f} per CPU s (load {os.getloadavg()[0]:.2f})",
                    flush=True,
                )
    loads.append(list(os.getloadavg()))

    torch.set_num_threads(thread_counts[0])
    flops = {"d2t2": ours.flops_per_window()}
    if theirs is not None:
        flops["d3rlpy"] = theirs.flops_per_window()
    analytic = {
        side: analytic_flops_per_window(
            args.embed, args.layers, args.context, args.act_dim, pruned=side == "d2t2"
        )
        for side in flops
    }

    rows = []
    for threads in thread_counts:
        rates = {
            "fp32": [statistics.median(g[i] for g in gemm[threads]) * 1e9 for i in (0, 1)],
            "bf16": [statistics.median(g[i] for g in gemm_bf16[threads]) * 1e9 for i in (0, 1)],
        }
        for name in names:
            # MFU against the GEMM rate of the precision the variant trains in
            precision = "fp32" if name == "d3rlpy" else args.precision
            peak_wall, peak_cpu = rates[precision]
            ups = statistics.median(walls[(threads, name)])
            ups_cpu = statistics.median(cpus[(threads, name)])
            per_window = flops["d3rlpy" if name == "d3rlpy" else "d2t2"]
            wps, wps_cpu = ups * args.batch_size, ups_cpu * args.batch_size
            row = {
                "threads": threads,
                "variant": name,
                "updates_per_s": ups,
                "windows_per_s": wps,
                "updates_per_s_all": walls[(threads, name)],
                "gflops_per_s": wps * per_window / 1e9,
                "gemm_gflops_per_s": peak_wall / 1e9,
                "mfu": wps * per_window / peak_wall,
                "windows_per_cpu_s": wps_cpu,
                "updates_per_cpu_s_all": cpus[(threads, name)],
                "gemm_gflops_per_cpu_s": peak_cpu / 1e9,
                "mfu_cpu": wps_cpu * per_window / peak_cpu,
                "precision": precision,
                "gemm_fp32_gflops_per_s": rates["fp32"][0] / 1e9,
                "gemm_bf16_gflops_per_s": rates["bf16"][0] / 1e9,
            }
            if name == "d2t2 fit":
                row["fit_wall_s_median"] = statistics.median(fit_walls[threads])
            rows.append(row)
        if theirs is not None:
            base = next(r for r in rows if r["threads"] == threads and r["variant"] == "d3rlpy")
            for r in rows:
                if r["threads"] == threads:
                    r["vs_d3rlpy"] = r["windows_per_s"] / base["windows_per_s"]
                    r["vs_d3rlpy_cpu"] = r["windows_per_cpu_s"] / base["windows_per_cpu_s"]

    result = {
        "steps": args.steps,
        "episode_length": args.episode_length,
        "obs_dim": args.obs_dim,
        "act_dim": args.act_dim,
        "context_length": args.context,
        "batch_size": args.batch_size,
        "embed": args.embed,
        "layers": args.layers,
        "heads": args.heads,
        "updates_timed": args.updates,
        "warmup_updates": args.warmup,
        "repeats": args.repeats,
        "flush_denormal": True,
        "torch": torch.__version__,
        "d3rlpy": None if theirs is None else __import__("d3rlpy").__version__,
        "flops_per_window_counted": flops,
        "flops_per_window_analytic": analytic,
        "gemm_gflops_wall_cpu_all": {str(k): v for k, v in gemm.items()},
        "gemm_bf16_gflops_wall_cpu_all": {str(k): v for k, v in gemm_bf16.items()},
        "device": args.device,
        "d2t2_precision": args.precision,
        "loadavg_samples": loads,
        "cpu_count": os.cpu_count(),
        "rows": rows,
    }
    print()
    print(
        f"{'threads':>7} {'variant':<10} {'updates/s':>10} {'windows/s':>10} {'GFLOP/s':>8} "
        f"{'GEMM':>7} {'MFU':>6} {'vs d3rlpy':>9} | {'win/CPU-s':>9} {'MFU/CPU':>7} "
        f"{'vs d3rlpy':>9}"
    )
    for r in rows:
        vs = f"{r['vs_d3rlpy']:.2f}x" if "vs_d3rlpy" in r else "-"
        vs_cpu = f"{r['vs_d3rlpy_cpu']:.2f}x" if "vs_d3rlpy_cpu" in r else "-"
        print(
            f"{r['threads']:>7} {r['variant']:<10} {r['updates_per_s']:>10.2f} "
            f"{r['windows_per_s']:>10.0f} {r['gflops_per_s']:>8.1f} {r['gemm_gflops_per_s']:>7.1f} "
            f"{r['mfu']:>6.1%} {vs:>9} | {r['windows_per_cpu_s']:>9.0f} {r['mfu_cpu']:>7.1%} "
            f"{vs_cpu:>9}"
        )
    print(
        f"FLOPs/window counted {', '.join(f'{k} {v / 1e6:.1f}M' for k, v in flops.items())}; "
        f"analytic {', '.join(f'{k} {v / 1e6:.1f}M' for k, v in analytic.items())}; "
        f"load averages {loads[0]} -> {loads[-1]}"
    )
    write_result(result, "train_speed.json", args)


if __name__ == "__main__":
    main()
