"""What a served request costs (issue 33 item 2): ours' actor over REST and in process.

    python benchmarks/serving_speed.py [--tasks frozenlake,tailgate] [--batch-sizes 1,64]
        [--steps 30] [--requests 20] [--seconds 10] [--json] [--out F] [--quick]

For each task, ``TASK-d2t2-steer-n`` (ours: FrozenLake's discrete actions, Tailgate's
continuous ones) is trained with :func:`d2t2.pipeline.run_pipeline` at the experiment's model
sizes and :data:`BUDGETS` (the critic's updates cut: they decide its weights, not what a
request costs) and registered, in a new temporary ``D2T2_HOME`` with a sqlite MLflow store
(:func:`profile_run.fresh_home`); MLflow's scoring server serves the version
(``mlflow models serve --env-manager local``, one torch thread: ``tests/mlflow_server.py``).

The histories are the dataset's own episodes, cut at step ``--steps`` (``observations``
s_0..s_t, ``actions`` and ``rewards`` of the t steps before; shorter episodes are skipped), as
a client sends them mid-episode. For each batch size B (one request = B histories), one
client sends the same request over and over, one at a time, ``--requests`` times or until
``--seconds`` have passed (at least 3), after one unmeasured warm-up, three ways:

* ``REST``: ``POST /invocations`` (``dataframe_split`` JSON, a new connection each request,
  as ``tests/test_rest_serving.py``): what a user gets, parsing and JSON included;
* ``in process``: :func:`d2t2.actors.predict_actions` on the parsed histories, one torch
  thread: the actor's replay, every history of the request one row of one batch;
* ``one at a time``: ``SteeringActor.history_actions(bundle, [h])`` per history, concatenated:
  the replay before issue 33 item 2, B x t single-row steps.

Latency median and p90 (ms per request), requests/s (1 / mean latency) and histories/s; every
way's actions are compared with the in-process batch's (``agree``: the share of histories
answered the same, continuous actions to 1e-5). ``--quick`` (a test runs it): ``--smoke``
training, batch sizes 1 and 4, 8-step histories, 3 requests each. Prints a markdown table,
writes ``benchmarks/results/serving_speed.json`` (not in ``--quick``), and with ``--json``
prints the JSON as its last line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parents[1]))  # tests.mlflow_server
from bench_output import run_facts, write_result  # noqa: E402
from profile_run import fresh_home  # noqa: E402

METHOD = "d2t2-steer-n"
#: the full run's budgets over each experiment's defaults: the model sizes, the transformers'
#: updates and the data as ``d2t2 run``; the critic's 5000 / 10000 updates cut to 500 (its size
#: is what a request pays for), Tailgate's Monte Carlo reference scores to --smoke's 10 episodes
BUDGETS = {
    "frozenlake": ["stages.value.trainer.max_steps=500"],
    "tailgate": ["stages.value.trainer.max_steps=500", "data.recipe_params.ref_episodes=10"],
}


def train(task: str, quick: bool):
    from d2t2.pipeline import run_pipeline

    overrides = [] if quick else BUDGETS[task]
    start = time.perf_counter()
    result = run_pipeline(
        f"{task}-{METHOD}", overrides, smoke=quick, progress=False, evaluate=False
    )
    return result, time.perf_counter() - start


def dataset_histories(
    dataset_id: str, steps: int, count: int, seed: int = 0
) -> tuple[list[dict], int]:
    """``count`` histories at step t = ``steps`` of the dataset's episodes longer than that
    (drawn without replacement while there are enough), as a client sends them (JSON lists);
    and how many episodes were long enough."""
    from d2t2.data.sources import load_trajectories

    store = load_trajectories(dataset_id)
    starts, lengths = store.episode_starts[:-1], store.episode_lengths
    long_enough = np.flatnonzero(lengths > steps)
    if long_enough.size == 0:
        raise SystemExit(
            f"{dataset_id}: no episode is longer than {steps} steps (max {lengths.max()})"
        )
    rng = np.random.default_rng(seed)
    episodes = rng.choice(long_enough, count, replace=count > long_enough.size)
    histories = []
    for e in episodes:
        a = int(starts[e])
        histories.append(
            {
                "observations": store.observations[a : a + steps + 1].tolist(),
                "actions": store.actions[a : a + steps].tolist(),
                "rewards": store.rewards[a : a + steps].tolist(),
            }
        )
    return histories, int(long_enough.size)


def timed(call, requests: int, seconds: float) -> tuple[list[float], object]:
    """Seconds of each of up to ``requests`` calls (at least 3, stopping once ``seconds`` have
    passed), after one unmeasured warm-up; and the last call's answer."""
    answer = call()
    latencies: list[float] = []
    deadline = time.perf_counter() + seconds
    while len(latencies) < requests and (len(latencies) < 3 or time.perf_counter() < deadline):
        start = time.perf_counter()
        answer = call()
        latencies.append(time.perf_counter() - start)
    return latencies, answer


def agreement(actions: np.ndarray, reference: np.ndarray) -> float:
    """The share of histories whose action equals the reference's (continuous: to 1e-5)."""
    a, r = np.asarray(actions), np.asarray(reference)
    if a.shape != r.shape:
        return 0.0
    if np.issubdtype(r.dtype, np.integer):
        same = a == r
    else:
        same = np.isclose(a, r, rtol=1e-5, atol=1e-5).reshape(len(r), -1).all(axis=1)
    return float(np.mean(same))


def measure(task: str, url: str, bundle_path: Path, pool: list[dict], args) -> list[dict]:
    from tests.test_rest_serving import post, split

    from d2t2.actors import SteeringActor, predict_actions
    from d2t2.bundle import load_bundle
    from d2t2.evaluation.rollout import one_thread
    from d2t2.serving import bundle_spaces, parse_histories

    bundle = load_bundle(bundle_path)
    spaces = bundle_spaces(bundle.manifest)

    def rest(body: str):
        status, text = post(url, body)
        if status != 200:
            raise SystemExit(f"{task}: /invocations answered {status}: {text[:300]}")
        return np.asarray(json.loads(text)["predictions"])

    rows = []
    with one_thread():
        for size in args.batch_sizes:
            batch = pool[:size]
            body = json.dumps(split(batch))
            histories = parse_histories(batch, spaces)
            calls = {
                "REST": lambda body=body: rest(body),
                "in process": lambda h=histories: predict_actions(bundle, h),
                "one at a time": lambda h=histories: np.concatenate(
                    [SteeringActor.history_actions(bundle, [one]) for one in h]
                ),
            }
            answers = {}
            for way, call in calls.items():
                latencies, answers[way] = timed(call, args.requests, args.seconds)
                ms = 1e3 * np.asarray(latencies)
                rows.append(
                    {
                        "task": task,
                        "batch": size,
                        "way": way,
                        "steps": args.steps,
                        "requests": len(latencies),
                        "median_ms": float(np.median(ms)),
                        "p90_ms": float(np.percentile(ms, 90)),
                        "requests_per_s": float(1e3 / ms.mean()),
                        "histories_per_s": float(size * 1e3 / ms.mean()),
                        "body_bytes": len(body),
                    }
                )
            for row in rows[-len(calls) :]:
                row["agree"] = agreement(answers[row["way"]], answers["in process"])
    return rows


def start_server(task: str, root: Path, uri: str, tracking_uri: str, servers: dict) -> None:
    """The scoring server of ``uri`` into ``servers[task]`` (its exception, if it fails)."""
    from tests.mlflow_server import start_model_server

    try:
        servers[task] = start_model_server(root / f"serve-{task}", uri, tracking_uri)
    except BaseException as err:  # noqa: BLE001 - re-raised by the main thread
        servers[task] = err


def bench(args) -> dict:
    results: dict = {"tasks": {}, "rows": []}
    servers: dict = {}
    starting: list[threading.Thread] = []
    with fresh_home() as root:
        try:
            pools = {}
            for task in args.tasks:
                result, train_s = train(task, args.quick)
                registered = result.tracking.registered
                # the server starts (tens of seconds) while the next task trains
                thread = threading.Thread(
                    target=start_server,
                    args=(task, root, registered.uri, os.environ["MLFLOW_TRACKING_URI"], servers),
                )
                thread.start()
                starting.append(thread)
                pool, eligible = dataset_histories(
                    result.dataset_id, args.steps, max(args.batch_sizes)
                )
                pools[task] = pool, result.bundle_path
                results["tasks"][task] = {
                    "experiment": result.experiment,
                    "model_uri": registered.uri,
                    "overrides": [] if args.quick else BUDGETS[task],
                    "smoke": args.quick,
                    "train_s": train_s,
                    "episodes_longer_than_steps": eligible,
                }
            server_start = time.perf_counter()
            for thread in starting:
                thread.join()
            results["server_wait_s"] = time.perf_counter() - server_start
            for task in args.tasks:
                if isinstance(servers[task], BaseException):
                    raise servers[task]
                pool, bundle_path = pools[task]
                results["rows"] += measure(task, servers[task].url, bundle_path, pool, args)
        finally:
            for thread in starting:
                thread.join()
            for server in servers.values():
                if not isinstance(server, BaseException):
                    server.stop()
    return results


def print_table(rows: list[dict]) -> None:
    print(
        "\n| task | histories per request | how | requests | median ms | p90 ms | requests/s "
        "| histories/s | agree |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['task']} | {r['batch']} | {r['way']} | {r['requests']} | "
            f"{r['median_ms']:.1f} | {r['p90_ms']:.1f} | {r['requests_per_s']:.2f} | "
            f"{r['histories_per_s']:.1f} | {r['agree']:.2f} |"
        )


def batched_replay(rows: list[dict]) -> dict:
    """Per task, at the largest batch: the in-process median one at a time / batched."""
    out = {}
    for task in dict.fromkeys(r["task"] for r in rows):
        size = max(r["batch"] for r in rows if r["task"] == task)
        cell = {r["way"]: r for r in rows if r["task"] == task and r["batch"] == size}
        before, after = cell["one at a time"]["median_ms"], cell["in process"]["median_ms"]
        out[task] = {
            "batch": size,
            "before_ms": before,
            "after_ms": after,
            "speedup": before / after,
            "rest_ms": cell["REST"]["median_ms"],
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])

    def int_list(text: str) -> list[int]:
        return [int(x) for x in text.split(",")]

    parser.add_argument("--tasks", type=lambda t: t.split(","), default=["frozenlake", "tailgate"])
    parser.add_argument("--batch-sizes", type=int_list, default=[1, 64])
    parser.add_argument("--steps", type=int, default=30, help="t of every history (default 30)")
    parser.add_argument("--requests", type=int, default=20, help="at most, per cell")
    parser.add_argument("--seconds", type=float, default=10.0, help="per cell, after 3 requests")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--out", default=None, help="default benchmarks/results/serving_speed.json")
    parser.add_argument("--quick", action="store_true", help="smoke models, a few requests")
    args = parser.parse_args()
    if args.quick:
        args.batch_sizes, args.steps, args.requests, args.seconds = [1, 4], 8, 3, 0.0
    unknown = set(args.tasks) - set(BUDGETS)
    if unknown:
        parser.error(f"--tasks: unknown {', '.join(sorted(unknown))} (known: {', '.join(BUDGETS)})")

    import torch

    torch.set_flush_denormal(True)
    start = time.perf_counter()
    results = bench(args)
    rows = results["rows"]
    print_table(rows)
    replay = batched_replay(rows)
    for task, r in replay.items():
        print(
            f"{task}, batch {r['batch']} in process: one at a time {r['before_ms']:.0f} ms, "
            f"batched replay {r['after_ms']:.0f} ms ({r['speedup']:.1f}x); REST {r['rest_ms']:.0f} ms"
        )
    result = {
        "method": METHOD,
        "steps": args.steps,
        "batch_sizes": args.batch_sizes,
        "batched_replay": replay,
        **results,
        "total_s": time.perf_counter() - start,
        **run_facts(torch_threads=1),
    }
    write_result(result, "serving_speed.json", args)


if __name__ == "__main__":
    main()
