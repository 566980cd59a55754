"""Progress off a terminal (issue 17): one line per stage milestone instead of redrawn tables."""

from __future__ import annotations

import io
import os
import subprocess
import sys

from lightning.pytorch.callbacks import RichProgressBar

from d2t2.pipeline.progress import MilestoneLines, progress_callback


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_rich_on_a_terminal_lines_elsewhere():
    assert isinstance(progress_callback("policy", _Tty()), RichProgressBar)
    assert isinstance(progress_callback("policy", io.StringIO()), MilestoneLines)


def test_a_piped_smoke_run_prints_a_few_lines_one_per_milestone(tmp_path):
    # the test's own (already migrated) MLflow store and D2T2 home, from conftest
    done = subprocess.run(
        [sys.executable, "-m", "d2t2.cli", "run", "gambling-d2t2", "--smoke"],
        capture_output=True,
        text=True,
        env=os.environ.copy(),
        cwd=tmp_path,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    lines = (done.stdout + done.stderr).splitlines()
    assert len(lines) <= 30, "\n".join(lines)
    for stage in ("value", "guidance", "latent", "policy"):
        assert any(line.startswith(f"[{stage}] done") for line in lines), lines
    assert not any("━" in line for line in lines)  # no progress-bar redraws
