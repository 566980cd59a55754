"""Window sampling throughput and memory on a 1M-step dataset (issue 2's benchmark).

    python benchmarks/windows.py [--steps 1000000] [--obs-dim 17] [--context 20] [--json]

Builds a synthetic dataset (17-dim observations, 6-dim actions, episodes of 1000 steps like
MuJoCo locomotion), then times the DataModule's training loader: random windows of length k
gathered per batch, converted to torch tensors, as a training step receives them. Prints a table,
writes ``benchmarks/results/windows.json``, and (with ``--json``) prints the JSON object as the
last line. Peak RSS is read from the kernel (``ru_maxrss``) and reported next to the dataset's
array bytes and the RSS before the dataset was built (Python + numpy + torch + Lightning).
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np

from bench_output import write_result  # noqa: E402


def rss_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--obs-dim", type=int, default=17)
    parser.add_argument("--act-dim", type=int, default=6)
    parser.add_argument("--episode-length", type=int, default=1000)
    parser.add_argument("--context", type=int, default=20)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--batches", type=int, default=400)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--out", default=None, help="default benchmarks/results/windows.json")
    parser.add_argument("--quick", action="store_true", help="seconds: tiny sizes, nothing written")
    args = parser.parse_args()
    if args.quick:
        args.steps, args.episode_length, args.batches = 20_000, 100, 20

    import gymnasium as gym
    import torch

    from d2t2.data import build_trajectories
    from d2t2.data.datamodule import TrajectoryDataModule

    torch.set_num_threads(2)
    baseline_rss = rss_mib()
    rng = np.random.default_rng(0)
    n = args.steps
    ends = np.zeros(n, dtype=bool)
    ends[args.episode_length - 1 :: args.episode_length] = True
    ends[-1] = True
    obs = rng.standard_normal((n, args.obs_dim), dtype=np.float32)
    store = build_trajectories(
        observations=obs,
        next_observations=np.roll(obs, -1, axis=0),
        actions=rng.uniform(-1, 1, (n, args.act_dim)).astype(np.float32),
        rewards=rng.standard_normal(n, dtype=np.float32),
        terminations=np.zeros(n, dtype=bool),
        truncations=ends,
        episode_starts=np.concatenate(([0], np.flatnonzero(ends) + 1)),
        observation_space=gym.spaces.Box(-np.inf, np.inf, (args.obs_dim,), np.float32),
        action_space=gym.spaces.Box(-1, 1, (args.act_dim,), np.float32),
        source="synthetic",
    )
    del obs
    array_bytes = sum(
        a.nbytes
        for a in (
            store.observations,
            store.next_observations,
            store.actions,
            store.rewards,
            store.terminations,
            store.truncations,
        )
    )
    dm = TrajectoryDataModule.from_trajectories(
        store,
        context_length=args.context,
        batch_size=args.batch_size,
        batches_per_epoch=args.batches,
        val_fraction=0.0,
    )
    loader = dm.train_dataloader()
    next(iter(loader))  # derived columns (returns-to-go, timesteps) are built once, not timed
    start = time.perf_counter()
    windows = 0
    for batch in loader:
        windows += batch["observations"].shape[0]
    elapsed = time.perf_counter() - start
    result = {
        "steps": n,
        "obs_dim": args.obs_dim,
        "context_length": args.context,
        "batch_size": args.batch_size,
        "windows_per_s": windows / elapsed,
        "dataset_array_mib": array_bytes / 2**20,
        "rss_before_dataset_mib": baseline_rss,
        "peak_rss_mib": peak_rss_mib(),
        "peak_rss_over_baseline_mib": peak_rss_mib() - baseline_rss,
        "torch_threads": torch.get_num_threads(),
    }
    result["peak_rss_over_baseline_vs_array_bytes"] = (
        result["peak_rss_over_baseline_mib"] / result["dataset_array_mib"]
    )
    print(f"{'metric':<40}{'value':>16}")
    for key, value in result.items():
        print(f"{key:<40}{value:>16,.2f}" if isinstance(value, float) else f"{key:<40}{value:>16}")
    write_result(result, "windows.json", args)


if __name__ == "__main__":
    main()
