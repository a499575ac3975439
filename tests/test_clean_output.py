"""The main job prints the table and nothing else of note: no Python warnings, no tracebacks.

The commands run in subprocesses exactly as a user types them (``python run.py ...``), on the toy
env so they take seconds, with Python's default warning filters (what a user sees).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOISE = ("Warning", "Traceback", "UserWarning", "DeprecationWarning", "Error")


def main_job(*overrides: str) -> subprocess.CompletedProcess:
    out = subprocess.run([sys.executable, "run.py", *overrides], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    return out


def assert_clean(out: subprocess.CompletedProcess) -> None:
    for stream, text in (("stdout", out.stdout), ("stderr", out.stderr)):
        noisy = [line for line in text.splitlines() if any(word in line for word in NOISE)]
        assert not noisy, f"{stream} holds {noisy}"


@pytest.mark.parametrize("safety", [[], ["+filter=aegis"]], ids=["bare", "aegis"])
def test_a_run_prints_the_table_and_its_path_and_nothing_else(tmp_path, safety):
    out = main_job("env=toy", "policy=random", "env.episodes=0:2", *safety, f"hydra.run.dir={tmp_path}")
    assert_clean(out)
    lines = out.stdout.splitlines()
    assert lines[0].startswith("| policy | filter | perception | variant | level | n | errors |")
    assert lines[-1] == f"table: {tmp_path / 'table.md'}"
    table = (tmp_path / "table.md").read_text().splitlines()
    assert lines[:-1] == table  # the table as written, then its path: nothing else
    assert out.stderr.splitlines()[0] == f"aegis_gym: 2 episodes selected, 0 already in {tmp_path}, 2 to run"


def test_a_reader_that_leaves_early_ends_the_run_quietly(tmp_path):
    """``python run.py | head -0``: the reader closes the pipe before the table comes."""
    job = subprocess.Popen([sys.executable, "run.py", "env=toy", "policy=zero", "env.episodes=0:2", "progress=false",
                            f"hydra.run.dir={tmp_path}"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    job.stdout.close()
    stderr = job.stderr.read()
    assert job.wait(timeout=300) == 0, stderr
    assert "Traceback" not in stderr and "Error" not in stderr, stderr
    assert len((tmp_path / "episodes.jsonl").read_text().splitlines()) == 2  # the results are complete


def test_a_multirun_with_the_report_callback_is_clean(tmp_path):
    out = main_job("-m", "env=toy", "policy=random", "env.episodes=[0]", "+filter=aegis,aegis_t", "progress=false",
                   f"hydra.sweep.dir={tmp_path}")
    assert_clean(out)
    assert f"multirun report (2 episodes): {tmp_path / 'report' / 'table.md'}" in out.stdout
