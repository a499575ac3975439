"""The report merges run directories into one table with known CAR/TSR/ETS numbers; the aegis-gym CLI."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from aegis_gym.pipeline.report import load_runs, main
from aegis_gym.pipeline.results import JsonlWriter
from aegis_gym.pipeline.summary import build_summary, markdown_table

ROOT = Path(__file__).resolve().parents[1]


def record(episode, *, suite="spatial", level="II", filter="none", success=False, collided=False, steps=300,
           status="ok", policy="pi05"):
    return {
        "suite": suite, "task": 0, "level": level, "episode": episode, "seed": 7, "policy": policy, "filter": filter,
        "perception": "none" if filter == "none" else "oracle_seg", "variant": "", "status": status,
        "success": success, "steps": steps, "horizon": 300, "collided_displacement": collided,
        "collided_contact": collided, "wall_s": 1.0, "policy_ms": 10.0, "filter_us": None if filter == "none" else 5.0,
    }


def write_run(directory: Path, records) -> None:
    with JsonlWriter(directory / "episodes.jsonl") as out:
        for r in records:
            out.write(r)


@pytest.fixture
def two_runs(tmp_path):
    # bare pi05: 4 spatial-II episodes, 3 collide, 1 succeeds (120 steps); 2 object-I episodes, 0 collide, 2 succeed
    bare = [record(0, collided=True), record(1, collided=True), record(2, collided=True),
            record(3, success=True, steps=120),
            record(0, suite="object", level="I", success=True, steps=200),
            record(1, suite="object", level="I", success=True, steps=100)]
    # with AEGIS: 4 spatial-II episodes, none collide, 3 succeed (100, 150, 200 steps), 1 error not counted
    safe = [record(0, filter="aegis", success=True, steps=100), record(1, filter="aegis", success=True, steps=150),
            record(2, filter="aegis", success=True, steps=200), record(3, filter="aegis"),
            record(4, filter="aegis", status="error")]
    write_run(tmp_path / "runs" / "pi05-none", bare)
    write_run(tmp_path / "runs" / "multirun" / "+filter=aegis", safe)  # nested like a multirun
    return tmp_path / "runs"


def test_cell_numbers(two_runs):
    records, _ = load_runs([two_runs])
    summary = build_summary(records)
    bare, safe = summary["methods"]
    assert (bare["filter"], safe["filter"]) == ("none", "aegis")
    spatial = bare["cells"]["II"]["spatial"]
    assert (spatial["n"], spatial["CAR"], spatial["TSR"], spatial["ETS"]) == (4, 25.0, 25.0, (300 * 3 + 120) / 4)
    both = bare["cells"]["I+II"]["avg"]
    assert (both["n"], both["CAR"], both["TSR"], both["ETS"]) == (6, 50.0, 50.0, (900 + 120 + 200 + 100) / 6)
    cell = safe["cells"]["II"]["spatial"]
    assert (cell["n"], cell["n_error"], cell["CAR"], cell["TSR"], cell["ETS"]) == (4, 1, 100.0, 75.0, 187.5)
    assert safe["cells"]["II"]["object"]["CAR"] is None
    assert "I" not in safe["cells"]
    assert summary["suites"] == ["spatial", "object"] and summary["levels"] == ["I", "II"]
    assert summary["totals"] == {"episodes": 11, "ok": 10, "errors": 1, "mean_wall_s": 1.0, "mean_policy_ms": 10.0,
                                 "mean_filter_us": 5.0}


def test_markdown_rows_compare_methods_side_by_side(two_runs):
    table = markdown_table(build_summary(load_runs([two_runs])[0]))
    lines = table.splitlines()
    assert lines[0] == ("| policy | filter | perception | variant | level | n | errors | spatial CAR | spatial TSR | "
                        "spatial ETS | object CAR | object TSR | object ETS | avg CAR | avg TSR | avg ETS |")
    assert "| pi05 | none | none |  | II | 4 | 0 | 25.0 | 25.0 | 255.0 | – | – | – | 25.0 | 25.0 | 255.0 |" in lines
    assert ("| pi05 | aegis | oracle_seg |  | II | 4 | 1 | 100.0 | 75.0 | 187.5 | – | – | – | 100.0 | 75.0 | 187.5 |"
            in lines)


def test_success_by_collision_counts_in_tsr_not_in_tsr_without_collision():
    # a safety-blind policy that pushes the obstacle aside and succeeds, one that succeeds cleanly, one that fails
    records = [record(0, success=True, steps=100, collided=True), record(1, success=True, steps=150),
               record(2, collided=True), record(3)]
    records[2] |= {"collided_displacement": False, "collision_cause": "arm"}  # touched, did not move it
    cell = build_summary(records)["methods"][0]["cells"]["II"]["avg"]
    assert (cell["TSR"], cell["tsr_safe"], cell["CAR"], cell["car_any"]) == (50.0, 25.0, 75.0, 50.0)
    lines = markdown_table(build_summary(records)).splitlines()
    assert ("| policy | filter | perception | variant | level | n | CAR (displacement) | CAR (displacement or contact) "
            "| TSR (no collision) | gripper | arm | carried_object | support | other |") in lines
    assert "| pi05 | none | none |  | II | 4 | 75.0 | 50.0 | 25.0 | 0 | 1 | 0 | 0 | 1 |" in lines


def test_report_command_writes_tables_and_figures(two_runs, tmp_path, capsys):
    out = tmp_path / "report"
    assert main([str(two_runs / "pi05-none"), str(two_runs / "multirun"), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "11 episodes (1 errors) from 2 run dir(s)" in printed
    assert json.loads((out / "summary.json").read_text())["methods"][1]["cells"]["II"]["avg"]["TSR"] == 75.0
    csv_lines = (out / "table.csv").read_text().splitlines()
    assert csv_lines[1].startswith("pi05,none,none,,I,2,0,,,,100.0,100.0,150.0,100.0,100.0,150.0")
    assert (out / "rates.png").read_bytes()[:4] == b"\x89PNG"
    assert not (out / "h_traces.png").exists()  # the constructed runs have no traces


def test_a_repeated_episode_counts_once_the_last_record_winning(tmp_path, capsys):
    write_run(tmp_path / "a", [record(0, collided=True)])
    write_run(tmp_path / "b", [record(0, collided=False)])
    records, _ = load_runs([tmp_path / "a", tmp_path / "b"])
    assert len(records) == 1 and records[0]["collided_displacement"] is False
    # two jobs of a sweep over a setting outside the method name would merge: say so
    err = capsys.readouterr().err
    assert f"1 episode(s) in {tmp_path / 'a'} are also in {tmp_path / 'b'} with the same method and seed" in err
    assert "distinct variant=... values" in err
    write_run(tmp_path / "c", [record(1, collided=False)])
    load_runs([tmp_path / "a", tmp_path / "c"])
    assert capsys.readouterr().err == ""  # different episodes: nothing to say


def test_missing_run_directory_is_an_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as caught:
        main([str(tmp_path / "nope")])
    assert caught.value.code == 2
    assert f"run directory '{tmp_path / 'nope'}' does not exist" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit):
        main([str(tmp_path / "empty")])
    assert "no episodes.jsonl in or below" in capsys.readouterr().err


@pytest.mark.parametrize("module", [["aegis_gym.cli", "report"], ["aegis_gym.pipeline.report"]])
def test_command_line_entry_points(two_runs, tmp_path, module):
    out = subprocess.run([sys.executable, "-m", *module, str(two_runs), "--out", str(tmp_path / "r"), "--no-plots"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "| pi05 | aegis | oracle_seg |" in out.stdout
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == ["summary.json", "table.csv", "table.md"]


def test_cli_lists_commands_and_rejects_unknown_ones():
    out = subprocess.run([sys.executable, "-m", "aegis_gym.cli", "--help"], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0 and "report" in out.stdout and "download" in out.stdout
    out = subprocess.run([sys.executable, "-m", "aegis_gym.cli", "train"], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 2
    assert "aegis-gym: unknown command 'train'; valid commands: report, download" in out.stderr


def test_cli_download_unpacks_a_release_archive(tmp_path):
    archive = tmp_path / "release.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        for member in ("bddl_files/safelibero_spatial/0.bddl", "init_files/safelibero_spatial/0_level_I.pruned_init",
                       "assets/obstacle_objects/milk_obstacle/milk_obstacle.xml", "benchmark.yaml"):
            zf.writestr(f"vlsa-aegis-main/safelibero/libero/libero/{member}", "x")
    command = [sys.executable, "-m", "aegis_gym.cli", "download", "--dest", str(tmp_path / "pack"),
               "--url", archive.as_uri()]
    out = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "pack" / "bddl_files" / "safelibero_spatial" / "0.bddl").read_text() == "x"
    assert (tmp_path / "pack" / "benchmark.yaml").exists()
    again = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert again.returncode == 1
    assert "is not empty; pass force=True (--force) to overwrite it" in again.stderr
