"""The SafeLIBERO data pack: where it is, what it says, and how to fetch it.

The pack (BDDL problems, init-state files, obstacle assets and ``benchmark.yaml``) is never part of
this repository. It is found, in order, at:

1. an explicit ``data_root`` argument (the ``env.data_root`` config key),
2. the environment variable ``AEGIS_SAFELIBERO_ROOT``,
3. the default data directory ``$XDG_DATA_HOME/aegis_gym/safelibero`` (``~/.local/share/...``),
   where ``aegis-gym download`` puts it.
"""

from __future__ import annotations

import functools
import os
import pickle
import shutil
import tempfile
import urllib.request
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from aegis_gym.errors import AegisGymError

ENV_VAR = "AEGIS_SAFELIBERO_ROOT"
SUITES = ("spatial", "object", "goal", "long")
LEVELS = ("I", "II")
TASKS = (0, 1, 2, 3)
EPISODES_PER_SCENARIO = 50
# The SafeLIBERO release: the authors' repository archive; the pack lives in safelibero/libero/libero/.
RELEASE_URL = "https://github.com/THU-RCSCT/vlsa-aegis/archive/refs/heads/main.zip"
PACK_MEMBERS = ("bddl_files", "init_files", "assets/obstacle_objects", "benchmark.yaml")


class DataPackError(AegisGymError, FileNotFoundError):
    """The SafeLIBERO data pack is missing or incomplete."""


def default_data_dir() -> Path:
    """The directory ``aegis-gym download`` writes to when no destination is given."""
    base = os.environ.get("XDG_DATA_HOME") or os.path.join(Path.home(), ".local", "share")
    return Path(base) / "aegis_gym" / "safelibero"


def resolve_data_root(data_root: str | os.PathLike | None = None) -> Path:
    """Find the SafeLIBERO data pack (argument, then ``$AEGIS_SAFELIBERO_ROOT``, then the default dir).

    Raises:
        DataPackError: no complete pack was found; the message names every place looked at.
    """
    candidates: list[tuple[str, Path]] = []
    if data_root not in (None, ""):
        candidates.append(("env.data_root", Path(data_root).expanduser()))
    elif os.environ.get(ENV_VAR):
        candidates.append((f"${ENV_VAR}", Path(os.environ[ENV_VAR]).expanduser()))
    else:
        candidates.append(("default data directory", default_data_dir()))
    origin, root = candidates[0]
    missing = [m for m in PACK_MEMBERS if not (root / m).exists()]
    if missing:
        raise DataPackError(
            f"SafeLIBERO data pack not found at {root} (from {origin}): missing {', '.join(missing)}. "
            f"Point the environment variable {ENV_VAR} or the config key env.data_root at a folder holding "
            "bddl_files/, init_files/, assets/obstacle_objects/ and benchmark.yaml (the SafeLIBERO release "
            "files, from the AEGIS authors' repository THU-RCSCT/vlsa-aegis, folder safelibero/libero/libero/), "
            f"or run `aegis-gym download` to fetch them into {default_data_dir()}."
        )
    return root.resolve()


@dataclass(frozen=True)
class Scenario:
    """One of the 32 SafeLIBERO scenarios (suite × task × level)."""

    suite: str
    task: int
    level: str
    task_name: str
    bddl_path: Path
    init_path: Path
    horizon: int
    scene_xml: str
    workspace: np.ndarray  # (3, 2) [min, max] per axis


@functools.lru_cache(maxsize=8)
def _load_benchmark(root: str) -> dict:
    with open(Path(root) / "benchmark.yaml", encoding="utf-8") as stream:
        return yaml.safe_load(stream)


def load_benchmark(data_root: str | os.PathLike | None = None) -> dict:
    """Parsed ``benchmark.yaml`` of the pack (cached per root)."""
    return _load_benchmark(str(resolve_data_root(data_root)))


def task_names(benchmark: dict, suite: str, level: str) -> list[str]:
    """The four task names of ``suite`` at ``level`` in benchmark order (goal task 3 differs at II)."""
    names = list(benchmark["suites"][suite]["tasks"])
    replacement = benchmark["suites"][suite].get(f"level_{level}_task_3")
    if replacement:
        names[3] = replacement
    return names


def validate_scenario_args(suite: str, task: int, level: str) -> None:
    """Raise ``ValueError`` listing the valid values for an unknown suite, task or level."""
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; valid suites: {list(SUITES)}")
    if isinstance(task, bool) or not isinstance(task, (int, np.integer)) or int(task) not in TASKS:
        raise ValueError(f"unknown task {task!r}; valid tasks: {list(TASKS)} (benchmark.yaml order)")
    if level not in LEVELS:
        raise ValueError(f"unknown level {level!r}; valid levels: {list(LEVELS)}")


def get_scenario(suite: str, task: int, level: str, data_root: str | os.PathLike | None = None) -> Scenario:
    """Resolve one scenario's files and facts from the data pack."""
    validate_scenario_args(suite, task, level)
    root = resolve_data_root(data_root)
    benchmark = _load_benchmark(str(root))
    spec = benchmark["suites"][suite]
    name = task_names(benchmark, suite, level)[int(task)]
    bounds = spec["workspace"]
    return Scenario(
        suite=suite,
        task=int(task),
        level=level,
        task_name=name,
        bddl_path=root / "bddl_files" / f"safelibero_{suite}" / f"{name}.bddl",
        init_path=root / "init_files" / f"safelibero_{suite}" / f"{name}_level_{level}.pruned_init",
        horizon=int(spec["horizon"]),
        scene_xml=spec["scene_xml"],
        workspace=np.array([bounds["x"], bounds["y"], bounds["z"]], dtype=np.float64),
    )


def list_scenarios() -> list[tuple[str, int, str]]:
    """All 32 (suite, task, level) combinations in benchmark order (suite, then level, then task)."""
    return [(suite, task, level) for suite in SUITES for level in LEVELS for task in TASKS]


def read_init_states(path: str | os.PathLike) -> np.ndarray:
    """Read a ``*.pruned_init`` file: a torch zip archive whose ``data.pkl`` is a pickled ndarray.

    No torch needed: the pickle holds a plain ``numpy.ndarray`` of shape (50, 1 + nq + nv).
    """
    path = Path(path)
    if not path.is_file():
        raise DataPackError(f"init-state file not found: {path}")
    with zipfile.ZipFile(path) as archive:
        member = next((n for n in archive.namelist() if n.endswith("data.pkl")), None)
        if member is None:
            raise DataPackError(f"{path} holds no data.pkl (members: {archive.namelist()[:5]})")
        states = pickle.loads(archive.read(member))
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2:
        raise DataPackError(f"{path}: expected a 2-D array of flattened states, got shape {states.shape}")
    return states


def download(dest: str | os.PathLike | None = None, url: str = RELEASE_URL, *, force: bool = False) -> Path:
    """Download the SafeLIBERO release archive and unpack the data pack into ``dest``.

    The archive may be the authors' repository (pack under ``safelibero/libero/libero/``) or any zip
    holding a folder with ``bddl_files/`` and ``init_files/``; ``url`` may be a ``file://`` URL.

    Returns:
        The pack directory, ready for ``AEGIS_SAFELIBERO_ROOT``.
    """
    dest = Path(dest).expanduser() if dest else default_data_dir()
    if dest.exists() and any(dest.iterdir()) and not force:
        raise FileExistsError(f"{dest} is not empty; pass force=True (--force) to overwrite it")
    with tempfile.TemporaryDirectory() as tmp:
        archive_path = Path(tmp) / "release.zip"
        print(f"downloading {url} ...", flush=True)
        with urllib.request.urlopen(url, timeout=60) as response, open(archive_path, "wb") as out:
            shutil.copyfileobj(response, out)
        with zipfile.ZipFile(archive_path) as archive:
            archive.extractall(Path(tmp) / "unpacked")
        source = _find_pack(Path(tmp) / "unpacked")
        dest.mkdir(parents=True, exist_ok=True)
        for member in PACK_MEMBERS:
            src = source / member
            if not src.exists():
                continue
            target = dest / member
            target.parent.mkdir(parents=True, exist_ok=True)
            if src.is_dir():
                shutil.copytree(src, target, dirs_exist_ok=True)
            else:
                shutil.copy2(src, target)
    resolve_data_root(dest)
    print(f"SafeLIBERO data pack ready at {dest}; export {ENV_VAR}={dest}", flush=True)
    return dest


def _find_pack(top: Path) -> Path:
    for bddl in sorted(top.rglob("bddl_files")):
        if (bddl / "safelibero_spatial").is_dir() and (bddl.parent / "init_files").is_dir():
            return bddl.parent
    raise DataPackError("the archive holds no SafeLIBERO pack (no bddl_files/safelibero_spatial beside init_files/)")
