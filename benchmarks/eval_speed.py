"""Evaluation speed: the batched engine, in both modes, against an official-DT-style loop.

    python benchmarks/eval_speed.py [--episodes 100] [--num-envs 10,100] [--naive-episodes N] [--json]

For each task (Hopper-v5 and d2t2/Tailgate-v0) an untrained DT-sized policy (PolicyStage,
3 layers, 128 dims, 1 head, context 20, return-to-go conditioning) is rolled out four ways:

* ``window``: :func:`d2t2.evaluation.rollout.run_episodes` in mode ``"window"`` (the default
  for this 3-layer policy) - ``num_envs`` sub-envs of a SyncVectorEnv, every step one batched
  forward over each sub-env's last K = 20 steps (the same actions as ``naive``);
* ``cache``: the same in mode ``"cache"``, one KV-cached step per env step (other actions
  once the window is full, since the policy has more than one layer);
* ``naive``: what official DT evaluation does - one env at a time, batch 1, and every step a
  full forward over the last K = 20 steps (left-padded, masked), no cache;
* ``env_only``: the same vector env and episode schedule stepped with a fixed zero action.

Episodes end at different lengths under different actions, so every figure is also reported
per env step, and the ratios compare time per env step: ``speedup_vs_naive_<mode>`` =
naive s/step / mode s/step (target >= 20), ``overhead_vs_env_only_<mode>`` = mode s/step /
env-only s/step (target <= 2); the unsuffixed ``speedup_vs_naive`` / ``overhead_vs_env_only``
are the default mode's (``default_mode``: what ``"auto"`` picks for this policy). All run on
one torch thread (faster for every variant on a shared 2-core machine; see
``d2t2.evaluation.rollout.one_thread``). ``--naive-episodes`` times the naive loop on fewer
episodes (it is the slow one); its per-step time is what the ratio uses.

Prints a table, writes ``benchmarks/results/eval_speed.json``, and with ``--json`` prints the
JSON object as the last line; its top-level ratios are Hopper's with the largest
``--num-envs`` (every row is under ``tasks``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_output import run_facts, write_result  # noqa: E402

TASKS = {
    # env id: (obs_dim, act_dim, return_scale, rtg target, max_timestep)
    "Hopper-v5": (11, 3, 1000.0, 3600.0, 1000),
    "d2t2/Tailgate-v0": (4, 1, 1.0, 1.0, 41),
}


def make_policy(obs_dim, act_dim, return_scale, max_timestep, context):
    from d2t2.stages import PolicyStage

    torch.manual_seed(0)
    policy = PolicyStage(
        obs_dim,
        act_dim,
        False,
        conditioning="rtg",
        context_length=context,
        n_embd=128,
        n_layer=3,
        n_head=1,
        max_timestep=max_timestep,
        return_scale=return_scale,
    )
    return policy.eval()


MODES = ("window", "cache")


def time_ours(policy, env_id, episodes, num_envs, target, mode):
    from d2t2.actors import TransformerActor
    from d2t2.conditioning import Token
    from d2t2.envs.make import make_env_fn
    from d2t2.evaluation.rollout import (
        ActionAdapter,
        ObservationAdapter,
        make_vector_env,
        run_episodes,
    )

    make = make_env_fn(env_id, {}, None)
    envs = make_vector_env(make, num_envs)
    space = envs.single_observation_space
    obs_dim = int(np.prod(space.shape))
    act_dim = int(np.prod(envs.single_action_space.shape))
    actor = TransformerActor(policy, Token("rtg", {}), num_envs, rtg_target=target, mode=mode)
    start = time.perf_counter()
    records = run_episodes(
        envs,
        actor,
        ObservationAdapter(space, None, obs_dim),
        ActionAdapter(envs.single_action_space, False, act_dim),
        episodes=episodes,
        seed=0,
    )
    elapsed = time.perf_counter() - start
    envs.close()
    return elapsed, sum(r.length for r in records)


def time_env_only(env_id, episodes, num_envs, kwargs=None, seed=0):
    """The same schedule as the engine (DISABLED autoreset, per-episode seeds), a fixed action
    (zeros; discrete: action 0)."""
    from d2t2.envs.make import make_env_fn
    from d2t2.evaluation.rollout import episode_seed, make_vector_env

    envs = make_vector_env(make_env_fn(env_id, kwargs or {}, None), num_envs)
    space = envs.single_action_space
    if isinstance(space, gym.spaces.Discrete):
        action = np.zeros(num_envs, dtype=np.int64)
    else:
        action = np.zeros((num_envs, *space.shape), dtype=np.float32)
    start = time.perf_counter()
    envs.reset(seed=[episode_seed(seed, i) for i in range(num_envs)])
    started, finished, steps = num_envs, 0, 0
    active = np.ones(num_envs, dtype=bool)
    while finished < episodes:
        _, _, terminated, truncated, _ = envs.step(action)
        steps += int(active.sum())
        done = terminated | truncated
        if done.any():
            finished += int((done & active).sum())
            seeds = [None] * num_envs
            for i in np.flatnonzero(done):
                active[i] = started < episodes
                seeds[i] = episode_seed(seed, started if active[i] else i)
                started += int(active[i])
            envs.reset(seed=seeds, options={"reset_mask": done})
    elapsed = time.perf_counter() - start
    envs.close()
    return elapsed, steps


def time_naive(policy, env_id, episodes, context, target):
    """Official DT evaluation: one env, batch 1, the last K steps recomputed every step (the
    same episode seeds as the engine)."""
    from d2t2.evaluation.rollout import episode_seed

    env = gym.make(env_id)
    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    steps = 0
    start = time.perf_counter()
    with torch.inference_mode():
        for episode in range(episodes):
            obs, _ = env.reset(seed=episode_seed(0, episode))
            states = [np.asarray(obs, dtype=np.float32)]
            actions: list[np.ndarray] = []
            rtg = [target]
            done = False
            while not done:
                t = len(states)
                lo = max(0, t - context)
                pad = context - (t - lo)
                s = np.zeros((context, obs_dim), np.float32)
                s[pad:] = np.array(states[lo:])
                a = np.zeros((context, act_dim), np.float32)
                if actions[lo:]:
                    a[pad : pad + len(actions[lo:])] = np.array(actions[lo:])
                r = np.zeros(context, np.float32)
                r[pad:] = rtg[lo:]
                ts = np.zeros(context, np.int64)
                ts[pad:] = np.arange(lo, t)
                mask = np.zeros(context, bool)
                mask[pad:] = True
                batch = {
                    "observations": torch.from_numpy(s)[None],
                    "actions": torch.from_numpy(a)[None],
                    "returns_to_go": torch.from_numpy(r)[None],
                    "timesteps": torch.from_numpy(ts)[None],
                    "mask": torch.from_numpy(mask)[None],
                }
                action = policy.predict_action(batch)[0].numpy()
                obs, reward, terminated, truncated, _ = env.step(action)
                steps += 1
                done = terminated or truncated
                actions.append(action)
                states.append(np.asarray(obs, dtype=np.float32))
                rtg.append(rtg[-1] - float(reward))
    elapsed = time.perf_counter() - start
    env.close()
    return elapsed, steps


def bench_task(env_id, args) -> list[dict]:
    """One row per ``num_envs`` setting; the naive loop (batch 1 by definition) runs once."""
    from d2t2.actors.modes import resolve_mode
    from d2t2.evaluation.rollout import one_thread

    obs_dim, act_dim, scale, target, max_t = TASKS[env_id]
    policy = make_policy(obs_dim, act_dim, scale, max_t, args.context)
    default = resolve_mode("auto", policy)
    naive_eps = args.naive_episodes or args.episodes
    rows = []
    with one_thread():
        for mode in MODES:  # warm up allocator and imports
            time_ours(policy, env_id, 10, 10, target, mode)
        naive_s, naive_steps = time_naive(policy, env_id, naive_eps, args.context, target)
        naive = naive_s / naive_steps
        for num_envs in args.num_envs:
            env_s, env_steps = time_env_only(env_id, args.episodes, num_envs)
            env_only = env_s / env_steps
            row = {
                "env": env_id,
                "episodes": args.episodes,
                "num_envs": num_envs,
                "context": args.context,
                "default_mode": default,
                "naive_episodes": naive_eps,
                "env_only_s": env_s,
                "env_only_steps": env_steps,
                "naive_s": naive_s,
                "naive_steps": naive_steps,
                "env_only_us_per_step": 1e6 * env_only,
                "naive_us_per_step": 1e6 * naive,
            }
            for mode in MODES:
                mode_s, mode_steps = time_ours(
                    policy, env_id, args.episodes, num_envs, target, mode
                )
                per_step = mode_s / mode_steps
                row[f"{mode}_s"] = mode_s
                row[f"{mode}_steps"] = mode_steps
                row[f"{mode}_us_per_step"] = 1e6 * per_step
                row[f"speedup_vs_naive_{mode}"] = naive / per_step
                row[f"overhead_vs_env_only_{mode}"] = per_step / env_only
            row["speedup_vs_naive"] = row[f"speedup_vs_naive_{default}"]
            row["overhead_vs_env_only"] = row[f"overhead_vs_env_only_{default}"]
            rows.append(row)
    return rows


#: the quick start's task and Tailgate: BC's actor against ours at each experiment's defaults
ACTOR_TASKS = ("frozenlake", "tailgate")


def bench_actors(args) -> list[dict]:
    """BC's actor and ours (the steering actor: every candidate code of every env in one policy
    forward, every proposed action in one critic forward) per env step, at the experiments'
    default model sizes, against the env-only floor of the same episodes. The bundles come from
    ``--smoke`` runs (4 updates per stage: the sizes are the defaults, the weights untrained),
    so the episodes differ between the two actors: compare per env step."""
    from d2t2.evaluation import evaluate_bundle
    from d2t2.evaluation.rollout import one_thread
    from d2t2.pipeline import run_pipeline
    from profile_run import fresh_home

    rows = []
    with fresh_home(), one_thread():
        for task in args.actor_tasks:
            row = {"task": task, "episodes": args.actor_episodes, "num_envs": args.actor_envs}
            for method in ("bc", "d2t2-steer-n"):
                result = run_pipeline(
                    f"{task}-{method}", smoke=True, progress=False, evaluate=False, register=False
                )
                env = result.config.env
                evaluate_bundle(result.bundle_path, episodes=2, num_envs=2, progress=False)
                start = time.perf_counter()
                evaluation = evaluate_bundle(
                    result.bundle_path,
                    episodes=args.actor_episodes,
                    num_envs=args.actor_envs,
                    seed=1,
                    progress=False,
                )
                seconds = time.perf_counter() - start
                steps = int(round(evaluation.metrics["length_mean"] * args.actor_episodes))
                env_s, env_steps = time_env_only(
                    env.id, args.actor_episodes, args.actor_envs, env.kwargs, seed=1
                )
                row[method] = {
                    "us_per_step": 1e6 * seconds / steps,
                    "env_only_us_per_step": 1e6 * env_s / env_steps,
                    "actor_us_per_step": 1e6 * (seconds / steps - env_s / env_steps),
                    "steps": steps,
                }
            bc, ours = row["bc"], row["d2t2-steer-n"]
            row["ours_over_bc"] = ours["us_per_step"] / bc["us_per_step"]
            row["ours_over_bc_actor_only"] = ours["actor_us_per_step"] / bc["actor_us_per_step"]
            rows.append(row)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument(
        "--num-envs",
        type=lambda text: [int(x) for x in text.split(",")],
        default=[10, 100],
        help="comma-separated sub-env counts, one row each (default 10,100)",
    )
    parser.add_argument("--context", type=int, default=20)
    parser.add_argument("--naive-episodes", type=int, default=None)
    parser.add_argument("--tasks", default=",".join(TASKS))
    parser.add_argument(
        "--actor-tasks",
        type=lambda text: [t for t in text.split(",") if t],
        default=list(ACTOR_TASKS),
        help="tasks whose default BC and ours actors are compared (empty: none)",
    )
    parser.add_argument("--actor-episodes", type=int, default=100)
    parser.add_argument("--actor-envs", type=int, default=10)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--out", default=None, help="default benchmarks/results/eval_speed.json")
    parser.add_argument("--quick", action="store_true", help="seconds: a few tiny episodes")
    args = parser.parse_args()
    if args.quick:
        args.episodes, args.num_envs, args.naive_episodes, args.context = 4, [2], 2, 4
        args.tasks, args.actor_tasks = "d2t2/Tailgate-v0", ["tailgate"]
        args.actor_episodes, args.actor_envs = 4, 2

    import d2t2  # noqa: F401  (registers the d2t2/ environments)

    torch.set_flush_denormal(True)
    rows = [row for env_id in args.tasks.split(",") for row in bench_task(env_id, args)]
    actors = bench_actors(args) if args.actor_tasks else []
    print(
        f"{'env':<18} {'envs':>5} {'mode':>7} {'steps':>7} {'us/step':>9} {'env-only':>9} "
        f"{'naive':>9} {'speedup':>8} {'overhead':>9}"
    )
    for r in rows:
        for mode in MODES:
            name = f"{mode}*" if mode == r["default_mode"] else mode
            print(
                f"{r['env']:<18} {r['num_envs']:>5} {name:>7} {r[f'{mode}_steps']:>7} "
                f"{r[f'{mode}_us_per_step']:>9.1f} {r['env_only_us_per_step']:>9.1f} "
                f"{r['naive_us_per_step']:>9.1f} {r[f'speedup_vs_naive_{mode}']:>7.1f}x "
                f"{r[f'overhead_vs_env_only_{mode}']:>8.2f}x"
            )
    print("* the default mode (auto) for this policy")
    if actors:
        print(
            f"\nactors at the experiments' defaults ({args.actor_episodes} episodes, "
            f"{args.actor_envs} envs): us per env step, whole rollout / env only / actor only"
        )
        for r in actors:
            cells = ", ".join(
                f"{m} {r[m]['us_per_step']:.0f} / {r[m]['env_only_us_per_step']:.0f} / "
                f"{r[m]['actor_us_per_step']:.0f}"
                for m in ("bc", "d2t2-steer-n")
            )
            print(
                f"  {r['task']}: {cells}; ours / BC {r['ours_over_bc']:.2f}x "
                f"(actor only {r['ours_over_bc_actor_only']:.2f}x)"
            )
    # Headline: the first task (Hopper) with the largest batch of sub-envs.
    head = max((r for r in rows if r["env"] == rows[0]["env"]), key=lambda r: r["num_envs"])
    result = {
        "headline": {"env": head["env"], "num_envs": head["num_envs"]},
        "default_mode": head["default_mode"],
        "speedup_vs_naive": head["speedup_vs_naive"],
        "overhead_vs_env_only": head["overhead_vs_env_only"],
        **{
            f"{ratio}_{mode}": head[f"{ratio}_{mode}"]
            for ratio in ("speedup_vs_naive", "overhead_vs_env_only")
            for mode in MODES
        },
        "tasks": rows,
        "actors": actors,
        **run_facts(torch_threads=1),
    }
    write_result(result, "eval_speed.json", args)


if __name__ == "__main__":
    main()
