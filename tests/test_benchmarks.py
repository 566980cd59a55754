"""benchmarks/methods.py's report computes the figures docs/results.md quotes right, and every
script under benchmarks/ runs in its ``--quick`` mode (so an API change cannot rot one unseen)."""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def methods(tmp_path, monkeypatch):
    spec = importlib.util.spec_from_file_location("bench_methods", ROOT / "benchmarks/methods.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    monkeypatch.setattr(module, "RESULTS", tmp_path / "results")
    monkeypatch.setattr(module, "ROOT", tmp_path)
    (tmp_path / "docs").mkdir()
    return module


def write_combo(module, condition, seed, successes):
    row = {
        "task": "frozenlake",
        "condition": condition,
        "seed": seed,
        "overrides": {"data.recipe_params.p": condition},
        "data": {"return_mean": 0.1, "success_rate": 0.1},
        "recipe": {"greedy_success": 0.7, "optimal_success": 0.8},
        "methods": {
            label: {
                "metrics": {
                    "return_mean": rate,
                    "success_rate": rate,
                    "pct_optimal": 100 * rate / 0.8,
                    "optimal_success": 0.8,
                },
                "train_s": 1.0,
                "eval_s": 0.5,
            }
            for label, rate in successes.items()
        },
    }
    path = module.combo_path("frozenlake", condition, seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(row))


def report_args(tmp_path, **given) -> argparse.Namespace:
    """``report frozenlake``'s options, the parser's defaults but for ``given``."""
    options = {"paired": None, "against": [], "seeds": None, "methods": None, **given}
    return argparse.Namespace(task="frozenlake", home=str(tmp_path), **options)


def test_report_gives_mean_and_standard_error_over_seeds(methods, tmp_path, capsys):
    for seed, (bc, iql) in enumerate([(0.5, 0.7), (0.7, 0.8), (0.6, 0.9)]):
        write_combo(methods, "0.6", seed, {"BC": bc, "IQL": iql})
    methods.cmd_report(report_args(tmp_path))
    summary = json.loads((tmp_path / "results" / "methods_frozenlake.json").read_text())
    cell = summary["conditions"]["0.6"]
    assert cell["seeds"] == [0, 1, 2]
    mean, se = cell["methods"]["IQL"]["success_rate"]
    assert mean == pytest.approx(0.8) and se == pytest.approx(0.1 / math.sqrt(3))
    assert cell["data"]["greedy_success"][0] == pytest.approx(0.7)
    assert cell["optimal_success"] == pytest.approx(0.8)
    out = capsys.readouterr().out
    assert "| 0.6 (n=3) | 0.6 ± 0.058 | 0.8 ± 0.058 |" in out
    assert (tmp_path / "docs" / "results_frozenlake.png").stat().st_size > 0


def test_report_pairs_a_method_with_every_other_seed_by_seed(methods, tmp_path, capsys):
    # IQL - BC per seed: +0.2, +0.1, +0.3; seed 3 has no IQL row and is left out of the pairs
    for seed, rates in enumerate(
        [{"BC": 0.5, "IQL": 0.7}, {"BC": 0.7, "IQL": 0.8}, {"BC": 0.6, "IQL": 0.9}, {"BC": 0.1}]
    ):
        write_combo(methods, "0.6", seed, rates)
    methods.cmd_report(report_args(tmp_path, paired="IQL"))
    out = capsys.readouterr().out
    assert "success_rate, IQL minus each method (paired over seeds)" in out
    assert "| 0.6 | +0.2 ± 0.058 (3 of 3 above) |" in out
    with pytest.raises(SystemExit, match="--paired VDT: not in these results"):
        methods.cmd_report(report_args(tmp_path, paired="VDT"))


def test_report_against_other_results_flags_a_fall_beyond_their_standard_error(
    methods, tmp_path, capsys, monkeypatch
):
    # before: BC 0.5/0.7/0.6 (mean 0.6, s.e. 0.058), IQL 0.7/0.8/0.9 (0.8, s.e. 0.058)
    for seed, (bc, iql) in enumerate([(0.5, 0.7), (0.7, 0.8), (0.6, 0.9)]):
        write_combo(methods, "0.6", seed, {"BC": bc, "IQL": iql})
    before = tmp_path / "before"
    (tmp_path / "results").rename(before)
    # now: BC 0.05 lower on every seed (within its s.e.), IQL 0.1 lower (beyond it)
    for seed, (bc, iql) in enumerate([(0.45, 0.6), (0.65, 0.7), (0.55, 0.8)]):
        write_combo(methods, "0.6", seed, {"BC": bc, "IQL": iql})
    methods.cmd_report(report_args(tmp_path, against=[str(before)]))
    out = capsys.readouterr().out
    assert re.search(
        r"\| 0\.6 \| BC \| 0\.55 ± 0\.058 \| 0\.6 ± 0\.058 \| -0\.05 ± \S+ \| no \|", out
    )
    assert re.search(
        r"\| 0\.6 \| IQL \| 0\.7 ± 0\.058 \| 0\.8 ± 0\.058 \| -0\.1 ± \S+ \| yes \|", out
    )


def test_report_keeps_only_the_seeds_and_methods_asked_for(methods, tmp_path, capsys):
    # seed 3 is an older run's (BC 0.1, VDT 0.9): --seeds 0,1,2 --methods BC,IQL leave it out
    for seed, (bc, iql) in enumerate([(0.5, 0.7), (0.7, 0.8), (0.6, 0.9)]):
        write_combo(methods, "0.6", seed, {"BC": bc, "IQL": iql})
    write_combo(methods, "0.6", 3, {"BC": 0.1, "IQL": 0.1, "VDT": 0.9})
    methods.cmd_report(report_args(tmp_path, seeds="0,1,2", methods="BC,IQL"))
    out = capsys.readouterr().out
    assert "| 0.6 (n=3) | 0.6 ± 0.058 | 0.8 ± 0.058 |" in out and "VDT" not in out
    summary = json.loads((tmp_path / "results" / "methods_frozenlake.json").read_text())
    assert set(summary["conditions"]["0.6"]["methods"]) == {"BC", "IQL"}


def test_evaluation_time_per_env_step_is_eval_seconds_over_episode_steps(methods):
    row = {"eval_s": 2.0, "metrics": {"episodes": 10.0, "length_mean": 40.0}}
    assert methods.eval_ms_per_step(row) == pytest.approx(5.0)  # 2 s over 400 steps
    assert methods.eval_ms_per_step({"eval_s": 2.0, "metrics": {}}) is None


def test_report_without_results_says_what_to_run(methods, tmp_path):
    with pytest.raises(SystemExit, match="run frozenlake"):
        methods.cmd_report(report_args(tmp_path))


def test_update_replaces_the_rerun_methods_rows_and_keeps_the_others(methods):
    write_combo(methods, "0.6", 0, {"BC": 0.5, "IQL": 0.7})
    path = methods.combo_path("frozenlake", "0.6", 0)
    old = json.loads(path.read_text())
    rerun = {"overrides": old["overrides"], "methods": {"IQL": {"metrics": {"success_rate": 0.9}}}}
    merged = methods.merged_rows(path, rerun)
    assert list(merged) == ["BC", "IQL"]
    assert merged["BC"] == old["methods"]["BC"]
    assert merged["IQL"]["metrics"]["success_rate"] == 0.9
    # rows made with other overrides are not comparable: refused
    with pytest.raises(ValueError, match="other overrides"):
        methods.merged_rows(path, {**rerun, "overrides": {"data.recipe_params.p": "0.8"}})


# --- every benchmark runs ---------------------------------------------------------------------

#: script -> (arguments, a line its output must hold); every script under benchmarks/ is here
QUICK_RUNS = {
    "eval_speed.py": ([], "ours / BC"),
    "methods.py": (["run", "gambling"], "[1/1] choice s0"),
    "precision_probe.py": ([], "| 10 | 3 |"),
    "profile_run.py": (["gambling-bc"], "where the fits' time goes"),
    "run_time.py": ([], "| gambling-bc |"),
    "serving_speed.py": ([], "tailgate, batch 4 in process: one at a time"),
    "smoke_time.py": (["gambling-bc"], "gambling-bc ("),
    "train_speed.py": ([], "d2t2 fit"),
    "update_profile.py": ([], "| gambling-d2t2-steer-n | ValueStage |"),
    "windows.py": ([], "windows_per_s"),
    "diagnostics/critic_mc.py": ([], "| 30 | 1 |"),
    "diagnostics/gambling_thesis.py": (["choice", "0", "dt,iql"], "choice seed 0 iql"),
    "diagnostics/more_episodes.py": (
        ["gambling", "choice", "BC,IQL", "--seeds", "0", "--episodes", "4"],
        "IQL - BC, paired",
    ),
    "diagnostics/steering_settings.py": (
        ["gambling", "choice", "0", "0:0.1,twin_margin=2:q_margin=0", "--method", "d2t2-steer-n"],
        "mean over 1 seeds",
    ),
    "diagnostics/tailgate_iql.py": (["30", "0", "0.7"], "d_mark 30 seed 0 expectile 0.7"),
    "diagnostics/value_check.py": (["frozenlake", "0.6", "0"], "| 0 |"),
}
#: modules the scripts import, not scripts
NOT_SCRIPTS = {"bench_output.py", "diagnostics/bench_setup.py"}


def test_every_benchmark_script_has_a_quick_run():
    scripts = {str(p.relative_to(ROOT / "benchmarks")) for p in (ROOT / "benchmarks").rglob("*.py")}
    assert scripts - NOT_SCRIPTS == set(QUICK_RUNS)


@pytest.mark.slow
@pytest.mark.parametrize("script", sorted(QUICK_RUNS))
def test_benchmark_runs_in_its_quick_mode(script, tmp_path):
    args, expected = QUICK_RUNS[script]
    env = {
        **os.environ,
        "D2T2_HOME": str(tmp_path / "home"),
        "MINARI_DATASETS_PATH": str(tmp_path / "minari"),
        "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'mlflow.db'}",
        "D2T2_BENCH_RESULTS": str(tmp_path / "results"),
        "D2T2_OFFLINE": "1",
    }
    done = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), *args, "--quick"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    assert expected in done.stdout, done.stdout[-2000:]
