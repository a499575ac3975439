"""Resume: a rerun into a run directory produces exactly the missing episodes, no duplicates, none lost."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_pipeline import FlakyPolicy, toy_config

from aegis_gym.pipeline import run
from aegis_gym.pipeline.results import KEY_FIELDS, JsonlWriter, latest_by_key, read_jsonl
from aegis_gym.policies.base import Policy

ROOT = Path(__file__).resolve().parents[1]


class SlowZeroPolicy(Policy):
    """The zero action, 10 ms per step: episodes slow enough to kill a job between two of them."""

    def act(self, obs, info):
        time.sleep(0.01)
        return np.array([0, 0, 0, 0, 0, 0, -1.0])


def keys(path: Path) -> list[tuple]:
    return [tuple(r[k] for k in KEY_FIELDS) for r in read_jsonl(path)]


def test_truncated_jsonl_resumes_exactly_the_missing_episodes(tmp_path):
    cfg = toy_config(tmp_path, "policy=random", "env.episodes=0:5")
    run(cfg)
    path = tmp_path / "episodes.jsonl"
    lines = path.read_text().splitlines(keepends=True)
    assert len(lines) == 5
    path.write_text("".join(lines[:2]) + lines[2][: len(lines[2]) // 2])  # killed while writing episode 2
    assert [r["episode"] for r in read_jsonl(path)] == [0, 1]
    summary = run(cfg)
    records = read_jsonl(path)
    assert [r["episode"] for r in records] == [0, 1, 2, 3, 4]
    assert len(set(keys(path))) == 5
    assert path.read_text().startswith("".join(lines[:2]))  # the finished episodes were kept, not rerun
    assert summary["totals"]["episodes"] == 5
    run(cfg)  # nothing left to do
    assert len(read_jsonl(path)) == 5


def test_a_partial_line_is_cut_before_appending(tmp_path):
    path = tmp_path / "x.jsonl"
    path.write_text('{"a": 1}\n{"a": 2')
    with JsonlWriter(path) as out:
        out.write({"a": 3})
    assert path.read_text() == '{"a": 1}\n{"a": 3}\n'


def test_widening_the_selection_runs_only_the_new_episodes(tmp_path):
    run(toy_config(tmp_path, "policy=zero", "env.episodes=[0,1]"))
    run(toy_config(tmp_path, "policy=zero", "env.episodes=0:4", "env.levels=all"))
    records = read_jsonl(tmp_path / "episodes.jsonl")
    assert [(r["level"], r["episode"]) for r in records] == [
        ("II", 0), ("II", 1), ("I", 0), ("I", 1), ("I", 2), ("I", 3), ("II", 2), ("II", 3)]


def test_a_narrower_selection_says_the_table_still_counts_the_earlier_episodes(tmp_path, capsys):
    run(toy_config(tmp_path, "policy=zero", "env.episodes=0:3"))
    assert "outside the selection" not in capsys.readouterr().err
    summary = run(toy_config(tmp_path, "policy=zero", "env.episodes=[2]"))
    err = capsys.readouterr().err
    assert "1 episodes selected, 1 already in" in err
    assert "the table also counts 2 earlier episodes of this directory outside the selection" in err
    assert summary["totals"]["episodes"] == 3


def test_errors_are_retried_on_resume_unless_told_not_to(tmp_path):
    flaky = ["policy=zero", "policy._target_=test_pipeline.FlakyPolicy", "policy.name=flaky"]
    FlakyPolicy.failing = {0, 2}
    try:
        run(toy_config(tmp_path, *flaky))
        FlakyPolicy.failing = {0}
        run(toy_config(tmp_path, *flaky, "resume.retry_errors=false"))
        assert len(read_jsonl(tmp_path / "episodes.jsonl")) == 3
        summary = run(toy_config(tmp_path, *flaky))
    finally:
        FlakyPolicy.failing = set()
    records = read_jsonl(tmp_path / "episodes.jsonl")
    assert [(r["episode"], r["status"]) for r in records] == [
        (0, "error"), (1, "ok"), (2, "error"), (0, "error"), (2, "ok")]
    assert {r["episode"]: r["status"] for r in latest_by_key(records)} == {0: "error", 1: "ok", 2: "ok"}
    assert summary["totals"] == summary["totals"] | {"episodes": 3, "ok": 2, "errors": 1}


def test_resuming_with_a_different_config_is_refused(tmp_path):
    run(toy_config(tmp_path, "policy=random", "env.episodes=[0]"))
    with pytest.raises(ValueError, match=r"holds episodes of a different config \(policy.scale: 1.0 -> 0.5\)"):
        run(toy_config(tmp_path, "policy=random", "policy.scale=0.5", "env.episodes=[0]"))
    run(toy_config(tmp_path, "policy=random", "env.episodes=[0]", "workers=2", "progress=true"))  # allowed


def test_killed_job_loses_at_most_the_episode_in_flight(tmp_path):
    command = [
        sys.executable, "run.py", "env=toy", "env.horizon=40", "env.episodes=0:6", "policy=zero",
        "policy._target_=test_resume.SlowZeroPolicy", "policy.name=slow", "progress=false", "output.plots=false",
        f"hydra.run.dir={tmp_path}",
    ]
    env = dict(os.environ, PYTHONPATH=f"{ROOT / 'tests'}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    path = tmp_path / "episodes.jsonl"
    job = subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while len(read_jsonl(path)) < 2 and time.monotonic() < deadline and job.poll() is None:
            time.sleep(0.05)
        job.send_signal(signal.SIGKILL)
    finally:
        job.wait(timeout=30)
    before = read_jsonl(path)
    assert 2 <= len(before) < 6
    finished = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=180)
    assert finished.returncode == 0, finished.stderr
    after = read_jsonl(path)
    assert after[: len(before)] == before
    assert sorted(r["episode"] for r in after) == [0, 1, 2, 3, 4, 5]
