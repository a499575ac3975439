"""A real single-node Slurm (munge, slurmctld, slurmd on 127.0.0.1) runs a ``launcher=slurm`` multirun.

The fixture writes its own ``slurm.conf`` and munge key in a temporary directory, starts the three
daemons as root (``scripts/setup.sh`` installs Debian's ``slurm-wlm`` and ``munge``), and stops
them afterwards. The multirun is the toy env through hydra-submitit-launcher's ``submitit_slurm``
launcher, exactly as on a cluster; its merged report must equal the one Hydra's basic launcher
writes for the same jobs.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DAEMONS = ("munged", "slurmctld", "slurmd", "sbatch", "sinfo", "squeue", "scancel", "scontrol")
START_TIMEOUT_S = 60.0
JOBS = ["env=toy", "policy=random", "env.horizon=8", "env.episodes=0:2", "+filter=aegis", "env.levels=[I],[II]",
        "progress=false", "output.plots=false"]

pytestmark = [pytest.mark.slow, pytest.mark.ci]


def _missing_reason() -> str | None:
    missing = [name for name in DAEMONS if shutil.which(name) is None]
    if missing:
        return f"Slurm is not installed ({', '.join(missing)} missing): run scripts/setup.sh as root (slurm-wlm, munge)"
    if os.geteuid() != 0:
        return "the single-node Slurm test starts slurmd, which must run as root"
    return None


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _node_memory_mb() -> int:
    """90 % of MemTotal: a node configured with more memory than slurmd finds is drained."""
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemTotal:"):
            return int(0.9 * int(line.split()[1]) / 1024)
    raise RuntimeError("no MemTotal in /proc/meminfo")


def _write_conf(base: Path, host: str) -> Path:
    conf = base / "slurm.conf"
    conf.write_text(f"""\
ClusterName=aegistest
SlurmctldHost={host}(127.0.0.1)
SlurmctldPort={_free_port()}
SlurmdPort={_free_port()}
AuthType=auth/munge
AuthInfo=socket={base / 'munge' / 'munge.sock'}
CredType=cred/munge
SlurmUser=root
SlurmdUser=root
StateSaveLocation={base / 'state'}
SlurmdSpoolDir={base / 'spool'}
SlurmctldPidFile={base / 'slurmctld.pid'}
SlurmdPidFile={base / 'slurmd.pid'}
SlurmctldLogFile={base / 'slurmctld.log'}
SlurmdLogFile={base / 'slurmd.log'}
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
SchedulerType=sched/backfill
MpiDefault=none
ReturnToService=2
KillWait=5
NodeName={host} NodeAddr=127.0.0.1 CPUs={os.cpu_count()} RealMemory={_node_memory_mb()} State=UNKNOWN
PartitionName=debug Nodes={host} Default=YES MaxTime=INFINITE State=UP
""")
    return conf


def _stop(pid_file: Path) -> None:
    if not pid_file.exists():
        return
    pid = int(pid_file.read_text().split()[0])
    deadline = time.monotonic() + 15.0
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.2)
    os.kill(pid, signal.SIGKILL)


def _drain(env: dict) -> None:
    """Let the jobs finish (submitit returns once a result file exists, before Slurm has cleaned up)."""
    if not Path(env["SLURM_CONF"]).exists():
        return
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        queue = subprocess.run(["squeue", "-h", "-o", "%i"], env=env, capture_output=True, text=True)
        if queue.returncode != 0 or not queue.stdout.strip():
            return
        time.sleep(0.5)
    subprocess.run(["scancel", "--full", "--user=root"], env=env, capture_output=True)
    time.sleep(2.0)


@pytest.fixture(scope="module")
def slurm_env(tmp_path_factory):
    """Environment variables (``SLURM_CONF``) of a running single-node cluster; stopped at the end."""
    reason = _missing_reason()
    if reason is not None:
        if os.environ.get("CI"):
            pytest.fail(reason)  # CI installs Slurm through the setup script: a skip would hide a broken install
        pytest.skip(reason)
    base = tmp_path_factory.mktemp("slurm")
    for sub in ("munge", "state", "spool"):
        (base / sub).mkdir()
    (base / "munge").chmod(0o700)
    key = base / "munge" / "munge.key"
    key.write_bytes(os.urandom(1024))
    key.chmod(0o600)
    host = socket.gethostname().split(".")[0]
    env = dict(os.environ, SLURM_CONF=str(_write_conf(base, host)))
    munge_socket = base / "munge" / "munge.sock"
    started: list[Path] = []
    try:
        subprocess.run(["munged", "--force", f"--key-file={key}", f"--socket={munge_socket}",
                        f"--pid-file={base / 'munge' / 'munged.pid'}", f"--log-file={base / 'munge' / 'munged.log'}",
                        f"--seed-file={base / 'munge' / 'munged.seed'}"], check=True, env=env)
        started.append(base / "munge" / "munged.pid")
        subprocess.run(["slurmctld", "-i"], check=True, env=env)
        started.append(base / "slurmctld.pid")
        subprocess.run(["slurmd"], check=True, env=env)
        started.append(base / "slurmd.pid")
        deadline = time.monotonic() + START_TIMEOUT_S
        state = ""
        while time.monotonic() < deadline:
            state = subprocess.run(["sinfo", "-h", "-o", "%T"], env=env, capture_output=True, text=True).stdout.strip()
            if state == "idle":
                break
            time.sleep(0.5)
        else:
            logs = "\n".join(p.read_text()[-2000:] for p in (base / "slurmctld.log", base / "slurmd.log") if p.exists())
            pytest.fail(f"the Slurm node did not become idle within {START_TIMEOUT_S:g} s (state {state!r}):\n{logs}")
        yield env
    finally:
        _drain(env)
        subprocess.run(["scontrol", "shutdown"], env=env, capture_output=True)
        subprocess.run(["munged", "--stop", f"--socket={munge_socket}"], env=env, capture_output=True)
        for pid_file in reversed(started):
            _stop(pid_file)


def _multirun(sweep_dir: Path, env: dict, *overrides: str) -> subprocess.CompletedProcess:
    command = [sys.executable, "run.py", "-m", *JOBS, f"hydra.sweep.dir={sweep_dir}", *overrides]
    out = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    return out


def test_slurm_multirun_runs_every_job_through_the_cluster_and_merges_the_report(slurm_env, tmp_path):
    out = _multirun(tmp_path / "slurm", slurm_env, "launcher=slurm", "hydra.launcher.partition=debug",
                    "hydra.launcher.cpus_per_task=1", "hydra.launcher.mem_gb=1", "hydra.launcher.timeout_min=5")
    assert "Submitit 'slurm' sweep output dir" in out.stdout + out.stderr
    # Every job ran as an element of a Slurm job array: submitit's folders are named <array id>_<index>.
    job_folders = sorted(p.name for p in (tmp_path / "slurm" / ".submitit").iterdir() if "_" in p.name and p.is_dir())
    assert len(job_folders) == 2 and all(re.fullmatch(r"\d+_[01]", name) for name in job_folders), job_folders
    for folder in job_folders:
        log = next((tmp_path / "slurm" / ".submitit" / folder).glob("*_log.err")).read_text()
        assert "aegis_gym: 2 episodes selected, 0 already in" in log
    summary = json.loads((tmp_path / "slurm" / "report" / "summary.json").read_text())
    assert summary["totals"] == summary["totals"] | {"episodes": 4, "ok": 4, "errors": 0}
    (method,) = summary["methods"]
    assert (method["policy"], method["filter"], method["perception"]) == ("random", "aegis", "oracle_seg")
    assert {level: cells["avg"]["n"] for level, cells in method["cells"].items()} == {"I": 2, "II": 2, "I+II": 4}
    assert all(cells["avg"]["ETS"] == 8.0 for cells in method["cells"].values())  # random never reaches the goal
    # The same jobs through Hydra's basic launcher give the same table, number for number.
    _multirun(tmp_path / "basic", dict(os.environ))
    basic = json.loads((tmp_path / "basic" / "report" / "summary.json").read_text())
    assert basic["methods"] == summary["methods"]
    table = (tmp_path / "slurm" / "report" / "table.md").read_text()
    assert table == (tmp_path / "basic" / "report" / "table.md").read_text()
    assert f"multirun report (4 episodes): {tmp_path / 'slurm' / 'report' / 'table.md'}" in out.stdout
