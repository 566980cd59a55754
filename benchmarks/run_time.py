"""What a user waits for: ``d2t2 run EXPERIMENT`` on fresh folders, and the README's quick start
with its install (issue 28; docs/benchmarks.md, "What a run costs").

    python benchmarks/run_time.py [EXPERIMENT ...] [--repeats 3] [--install] [--quick]

For each experiment (default: ``frozenlake-d2t2-steer-n`` and ``tailgate-d2t2-steer-n``), the
``d2t2`` command of this environment runs ``d2t2 run EXPERIMENT --no-progress --json``
``--repeats`` times, each in new empty folders (``D2T2_HOME``, ``MINARI_DATASETS_PATH`` and
``MLFLOW_TRACKING_URI``): the dataset is made, every stage trained, the policy evaluated, logged
and registered, the process's start-up included. Wall seconds (min, median, max) and the
evaluation's headline metrics of each repeat.

``--install`` also times the README's quick start exactly as a new user runs it: a ``git clone``
of this checkout into a temporary folder, then the command after the README's
``<!-- ci:main -->`` marker (the one ``.ci/run`` reads) in a shell there - the virtual
environment, ``pip install`` and the first ``d2t2 run`` - and, on its own, the same command up to
the ``d2t2 run`` (the install). ``--quick`` (a test runs it): one ``--smoke`` run of
``gambling-bc``, no install. Prints a table, writes ``benchmarks/results/run_time.json`` (not in
``--quick``), and with ``--json`` prints the JSON as its last line.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

from bench_output import write_result  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MARKER = "<!-- ci:main -->"


def readme_command(marker: str = MARKER) -> str:
    """The first shell line of the code block after ``marker`` in README.md (as .ci/run)."""
    lines = (ROOT / "README.md").read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if marker in line)
    inside = False
    for line in lines[start + 1 :]:
        if line.startswith("```"):
            if inside:
                break
            inside = True
            continue
        if inside and line.strip():
            return line.strip()
    raise SystemExit(f"README.md has no command after {marker}")


def fresh_env(root: Path) -> dict[str, str]:
    return {
        **os.environ,
        "D2T2_HOME": str(root / "home"),
        "MINARI_DATASETS_PATH": str(root / "minari"),
        "MLFLOW_TRACKING_URI": f"sqlite:///{root / 'mlflow.db'}",
    }


def timed_shell(command: str, cwd: Path, env: dict[str, str]) -> tuple[float, str]:
    start = time.perf_counter()
    done = subprocess.run(
        ["bash", "-euo", "pipefail", "-c", command],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
    )
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"{command!r} failed ({done.returncode}):\n{done.stderr[-3000:]}")
    return seconds, done.stdout


def last_json(stdout: str) -> dict:
    for line in reversed(stdout.strip().splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    return {}


def time_runs(experiment: str, repeats: int, smoke: bool) -> dict:
    rows = []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory(prefix="d2t2-run-time-") as tmp:
            flags = "--no-progress --json" + (" --smoke" if smoke else "")
            seconds, out = timed_shell(
                f"d2t2 run {experiment} {flags}", Path(tmp), fresh_env(Path(tmp))
            )
        metrics = last_json(out).get("evaluation", {}).get("metrics", {})
        keep = ("success_rate", "return_mean", "crash_rate", "normalized_score_mean")
        rows.append({"seconds": seconds, "metrics": {k: metrics[k] for k in keep if k in metrics}})
    walls = [r["seconds"] for r in rows]
    return {
        "experiment": experiment,
        "smoke": smoke,
        "runs": rows,
        "seconds_min": min(walls),
        "seconds_median": statistics.median(walls),
        "seconds_max": max(walls),
    }


def time_quick_start() -> dict:
    """The README's quick start in a fresh clone: the whole command, then its install part."""
    command = readme_command()
    install, sep, _ = command.rpartition(" && d2t2 run ")
    if not sep:
        raise SystemExit(f"the quick start {command!r} does not end in `&& d2t2 run ...`")
    out = {"command": command}
    for part, line in (("whole", command), ("install", install)):
        with tempfile.TemporaryDirectory(prefix="d2t2-quick-start-") as tmp:
            clone = Path(tmp) / "d2t2"
            subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
            seconds, _ = timed_shell(line, clone, fresh_env(Path(tmp)))
        out[f"{part}_seconds"] = seconds
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("experiments", nargs="*")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--install", action="store_true", help="also time the README's quick start")
    parser.add_argument("--quick", action="store_true", help="seconds: one smoke run, no install")
    parser.add_argument("--json", action="store_true", help="print the JSON as the last line")
    parser.add_argument("--out", default=None, help="default benchmarks/results/run_time.json")
    args = parser.parse_args()
    if shutil.which("d2t2") is None:
        raise SystemExit("the d2t2 command is not on PATH: install the project first (README)")
    if args.quick:
        args.experiments, args.repeats, args.install = ["gambling-bc"], 1, False
    experiments = args.experiments or ["frozenlake-d2t2-steer-n", "tailgate-d2t2-steer-n"]
    result = {
        "cpus": os.cpu_count(),
        "load_before": os.getloadavg()[0],
        "date": time.strftime("%Y-%m-%d"),
        "runs": [time_runs(e, args.repeats, args.quick) for e in experiments],
    }
    if args.install:
        result["quick_start"] = time_quick_start()
    print("| experiment | wall s (min / median / max) | metrics per run |\n|---|---|---|")
    for row in result["runs"]:
        metrics = "; ".join(
            ", ".join(f"{k} {v:.3g}" for k, v in r["metrics"].items()) for r in row["runs"]
        )
        print(
            f"| {row['experiment']} | {row['seconds_min']:.0f} / {row['seconds_median']:.0f} / "
            f"{row['seconds_max']:.0f} | {metrics} |"
        )
    if "quick_start" in result:
        q = result["quick_start"]
        print(
            f"\nREADME quick start `{q['command']}`: {q['whole_seconds']:.0f} s in all, "
            f"{q['install_seconds']:.0f} s of it the install"
        )
    write_result(result, "run_time.json", args)


if __name__ == "__main__":
    main()
