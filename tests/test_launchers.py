"""Multiruns through Hydra's launchers: job directories named by the overrides, one table per job."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from aegis_gym.pipeline.report import load_runs

ROOT = Path(__file__).resolve().parents[1]
TINY = ["env=toy", "policy=zero", "env.horizon=5", "env.episodes=[0]", "progress=false", "output.plots=false"]


def multirun(sweep_dir: Path, *overrides: str) -> subprocess.CompletedProcess:
    command = [sys.executable, "run.py", "-m", *TINY, f"hydra.sweep.dir={sweep_dir}", *overrides]
    out = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    return out


NAMED = ["env=toy", "policy=zero", "env.horizon=5", "env.episodes=[0]"]  # TINY less the excluded keys


def job_dirs(sweep_dir: Path) -> list[str]:
    return sorted(p.parent.relative_to(sweep_dir).as_posix() for p in sweep_dir.rglob("episodes.jsonl"))


def dir_name(*swept: str) -> str:
    """Hydra's override_dirname: the job's overrides, sorted, joined by commas."""
    return ",".join(sorted([*NAMED, *swept]))


def test_basic_multirun_names_job_dirs_by_overrides_and_merges(tmp_path):
    multirun(tmp_path, "env.levels=[I],[II]", "seed=0,1")
    assert job_dirs(tmp_path) == sorted(dir_name(f"env.levels=[{level}]", f"seed={seed}")
                                        for level in ("I", "II") for seed in (0, 1))
    assert dir_name("env.levels=[I]", "seed=1") == "env.episodes=[0],env.horizon=5,env.levels=[I],env=toy,policy=zero,seed=1"
    records, _ = load_runs([tmp_path])
    assert sorted((r["level"], r["seed"] != 0) for r in records) == [("I", True)] * 2 + [("II", True)] * 2


def test_joblib_launcher_runs_jobs_in_parallel_processes(tmp_path):
    out = multirun(tmp_path, "launcher=joblib", "+filter=aegis,aegis_t")
    assert "Joblib.Parallel(n_jobs=2,backend=loky" in out.stdout + out.stderr
    assert job_dirs(tmp_path) == [dir_name("+filter=aegis"), dir_name("+filter=aegis_t")]
    assert sorted(r["filter"] for r in load_runs([tmp_path])[0]) == ["aegis", "aegis_t"]
    # The multirun callback merged both jobs into one table.
    table = (tmp_path / "report" / "table.md").read_text()
    assert "| zero | aegis | oracle_seg |" in table and "| zero | aegis_t | oracle_seg |" in table
    assert f"multirun report (2 episodes): {tmp_path / 'report' / 'table.md'}" in out.stdout


def test_submitit_local_launcher_runs_a_two_job_multirun(tmp_path):
    multirun(tmp_path, "launcher=submitit_local", "env.levels=[I],[II]")
    assert job_dirs(tmp_path) == [dir_name("env.levels=[II]"), dir_name("env.levels=[I]")]
    assert sorted(r["level"] for r in load_runs([tmp_path])[0]) == ["I", "II"]
    assert list((tmp_path / ".submitit").iterdir())
