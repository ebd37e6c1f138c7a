"""The data commands through the real ``flowdpt`` executable: collect, data check, and their errors."""
import json
import subprocess
import sys

from flowdpt import cli

from conftest import COLLECT_PATTERN, REPO, cli_env


def test_cli_subprocesses_run_this_checkout():
    """The CLI tests must exercise this tree, not whatever an editable install last pointed at."""
    p = subprocess.run([sys.executable, "-c", "import flowdpt.cli; print(flowdpt.cli.__file__)"], env=cli_env(),
                       capture_output=True, text=True, cwd="/", check=True)
    assert p.stdout.strip() == str(REPO / "flowdpt" / "cli" / "__init__.py")
    assert cli.__file__ == str(REPO / "flowdpt" / "cli" / "__init__.py")


def test_collect_then_data_check_json_accepts(collected, run_cli, capsys):
    """Acceptance: `flowdpt collect --tasks ... --out DIR --episodes N` makes a dataset `data check --json` accepts."""
    assert "collected 5 task(s), skipped 0 complete task(s)" in collected.stdout
    for name in collected.tasks:
        assert name in collected.stdout
    p = run_cli(["data", "check", collected.root, "--json"], check=0)
    rep = json.loads(p.stdout)
    assert rep["ok"] and rep["errors"] == []
    assert rep["tasks"] == 5 and rep["groups"] == 2 and rep["files"] == 5
    assert sorted(r["task"] for r in rep["per_task"]) == sorted(collected.tasks)
    splits = {r["task"]: r["split"] for r in rep["per_task"]}
    assert splits["point-goal/angle-004.5"] == "test" and splits["point-goal/angle-000.0"] == "train"
    assert cli.main(["data", "check", str(collected.root)]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1].startswith("OK: 5 tasks, 2 groups, 5 files")


def test_recollect_skips_complete_tasks(collected, run_cli):
    before = {p: p.stat().st_mtime_ns for p in collected.root.rglob("*") if p.is_file()}
    p = run_cli(["collect", "--tasks", COLLECT_PATTERN, "--out", collected.root, "--episodes", collected.episodes,
                 "--workers", 1], check=0)
    assert "collected 0 task(s), skipped 5 complete task(s)" in p.stdout
    after = {p: p.stat().st_mtime_ns for p in collected.root.rglob("*") if p.is_file()}
    assert after == before


def test_unknown_task_suggests_and_exits_2(run_cli, tmp_path):
    p = run_cli(["collect", "--tasks", "point-goal/angle-00", "--out", tmp_path / "x"], check=2)
    assert p.stderr.startswith("flowdpt: error: unknown task 'point-goal/angle-00'; did you mean")
    assert "'point-goal/angle-000.0'" in p.stderr
    assert "Traceback" not in p.stderr and not (tmp_path / "x").exists()


def test_bad_inputs_in_process(tmp_path, capsys, monkeypatch):
    rc = cli.main(["collect", "--tasks", "Walker2d-v3", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and "unknown task 'Walker2d-v3'" in err and "'Walker2d-v4'" in err
    monkeypatch.setitem(sys.modules, "mujoco", None)  # the suite is missing, installed or not
    rc = cli.main(["collect", "--tasks", "Hopper-v4", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and "flowdpt[mujoco]" in err and "Hopper-v4" in err
    rc = cli.main(["collect", "--tasks", "point-goal/angle-000.0", "--out", str(tmp_path / "x"), "--episodes", "3",
                   "--schedule", "cosine"])
    err = capsys.readouterr().err
    assert rc == 2 and "unknown noise schedule 'cosine'" in err and "exponential, linear, power" in err
    assert not [p for p in (tmp_path / "x").rglob("*") if p.is_file()], "a failed collect left files behind"
    rc = cli.main(["collect", "--tasks", "point-goal/angle-000.0", "--out", str(tmp_path / "y"), "--episodes", "0"])
    err = capsys.readouterr().err
    assert rc == 2 and "episodes=0" in err and not (tmp_path / "y").exists()
    rc = cli.main(["--plugin", "no_such_plugin_module_xyz", "tasks", "list"])
    err = capsys.readouterr().err
    assert rc == 2 and "could not import plugin module 'no_such_plugin_module_xyz'" in err


def test_data_check_without_metadata_exits_1(run_cli, tmp_path, handmade):
    import shutil
    src = handmade.tasks["handmade/task-b"].dir
    dst = tmp_path / "ds" / "task-b"
    shutil.copytree(src, dst)
    (dst / "task-b.json").unlink()
    p = run_cli(["data", "check", tmp_path / "ds"], check=1)
    assert f"error: {dst}: no metadata file task-b.json" in p.stderr
    assert "FAILED: 0 tasks" in p.stdout
