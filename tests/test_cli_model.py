"""Model-side CLI: ``flowdpt model summary``, ``flowdpt eval`` online/offline on the tiny trained checkpoint,
its error for a directory without a checkpoint, and ``flowdpt demo --quick`` end to end."""
from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO

PAPER_COUNT = 928_053_513


def _total(stdout: str) -> int:
    m = re.search(r"^total: ([\d,]+)$", stdout, re.M)
    assert m, stdout
    return int(m.group(1).replace(",", ""))


def _is_png(path) -> bool:
    return path.exists() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 1000


# ------------------------------------------------------------------------------------------------ summary
def test_model_summary_paper_within_one_percent(run_cli):
    p = run_cli(["model", "summary", "--preset", "paper"], check=0)
    total = _total(p.stdout)
    assert abs(total - PAPER_COUNT) / PAPER_COUNT < 0.01, total
    assert "transformer + BOS: 453,313,024" in p.stdout
    assert "layers 16  heads 24  d_model 1536  d_ff 6144  context 4096" in p.stdout
    assert "x 36 groups" in p.stdout and "ratio 0.99" in p.stdout


def test_model_summary_of_a_checkpoint(run_cli, tiny_run):
    from flowdpt.training import load_checkpoint
    p = run_cli(["model", "summary", "--checkpoint", tiny_run.ckpt], check=0)
    assert _total(p.stdout) == load_checkpoint(tiny_run.ckpt)[0].num_params()
    assert "x 2 groups" in p.stdout


def test_python_m_flowdpt_cli_runs():
    p = subprocess.run([sys.executable, "-m", "flowdpt.cli", "model", "summary", "--preset", "tiny", "--groups", "1"],
                       capture_output=True, text=True, cwd=str(REPO), timeout=120)
    assert p.returncode == 0, p.stderr
    assert "layers 4  heads 4  d_model 128" in p.stdout


# --------------------------------------------------------------------------------------------------- eval
def _check_records(res, meta, mode):
    recs = res["records"]
    tasks = sorted({r["task"] for r in recs})
    assert tasks == sorted(t for t, m in meta.items() if m["split"] == "test")
    assert len(recs) == len(tasks) * 2 * 2  # 2 seeds x 2 episodes
    assert sorted({r["seed"] for r in recs}) == [0, 1]
    for r in recs:
        m = meta[r["task"]]
        want = (r["raw"] - m["random_score"]) / (m["demonstrator_score"] - m["random_score"])
        assert r["normalized"] == pytest.approx(want, rel=1e-9, abs=1e-12)
        assert r["mode"] == mode and np.isfinite(r["raw"])
    assert res["mode"] == mode


def test_eval_online_writes_results_and_plot(run_cli, tiny_run):
    meta = json.loads((tiny_run.ckpt / "metadata.json").read_text())
    p = run_cli(["eval", tiny_run.ckpt, "--tasks", "test", "--mode", "online", "--episodes", 2, "--seeds", 2,
                 "--device", "cpu"], check=0)
    out = tiny_run.out / "eval" / f"{tiny_run.ckpt.name}-online"  # the default: the run's eval/, not the checkpoint
    res = json.loads((out / "results.json").read_text())
    _check_records(res, meta, "online")
    assert sorted({r["episode"] for r in res["records"]}) == [1, 2]
    curve = res["summary"]["overall"]["curve"]
    assert [c["episode"] for c in curve] == [1, 2]
    assert all(c["low"] <= c["iqm"] <= c["high"] for c in curve)
    assert _is_png(out / "online.png")
    assert "results:" in p.stdout and "iqm" in p.stdout


def test_eval_retrieval_policies_have_their_own_directories(run_cli, tiny_run):
    """--policy retrieval and --retrieval-lambda write next to the model's results, never into them; retrieval
    with an empty context is refused by name."""
    common = ["eval", tiny_run.ckpt, "--tasks", "point-goal/angle-004.5", "--mode", "offline", "--episodes", 2,
              "--seeds", 2, "--prompt-size", 8, "--prompt-source", "dataset", "--data", tiny_run.data,
              "--device", "cpu"]
    run_cli(common + ["--policy", "retrieval"], check=0)
    run_cli(common + ["--retrieval-lambda", 10], check=0)
    long = [x if x != 8 else 48 for x in common]  # a prompt longer than the context (32)
    run_cli(long + ["--retrieval-lambda", 10, "--prompt-select", "nearest"], check=0)
    meta = json.loads((tiny_run.ckpt / "metadata.json").read_text())
    for d in ("offline-retrieval", "offline-mix10", "offline-mix10-nearest"):
        res = tiny_run.out / "eval" / f"{tiny_run.ckpt.name}-{d}" / "results.json"
        _check_records(json.loads(res.read_text()), meta, "offline")
    p = run_cli(common + ["--policy", "retrieval", "--empty-context"])
    assert p.returncode != 0 and "retrieval policy acts from a prompt" in p.stderr
    p = run_cli(common + ["--policy", "retrieval", "--retrieval-lambda", 3])
    assert p.returncode != 0 and "retrieval_lambda=3 mixes it into the model's" in p.stderr


def test_eval_offline_with_prompt_size(run_cli, tiny_run, tmp_path):
    meta = json.loads((tiny_run.ckpt / "metadata.json").read_text())
    out = tmp_path / "off"
    run_cli(["eval", tiny_run.out, "--tasks", "test", "--mode", "offline", "--episodes", 2, "--seeds", 2,
             "--prompt-size", 8, "--device", "cpu", "--out", out], check=0)
    res = json.loads((out / "results.json").read_text())
    _check_records(res, meta, "offline")
    assert {r["prompt_size"] for r in res["records"]} == {8}
    assert [c["prompt_size"] for c in res["summary"]["overall"]["curve"]] == [8]
    assert _is_png(out / "offline.png")
    # the same command again gives the same numbers (seeded envs, agent noise and bootstrap)
    out2 = tmp_path / "off2"
    run_cli(["eval", tiny_run.out, "--tasks", "test", "--mode", "offline", "--episodes", 2, "--seeds", 2,
             "--prompt-size", 8, "--device", "cpu", "--out", out2], check=0)
    res2 = json.loads((out2 / "results.json").read_text())
    assert [r["raw"] for r in res2["records"]] == [r["raw"] for r in res["records"]]
    assert res2["summary"] == res["summary"]


def test_eval_without_checkpoint_fails_clearly(run_cli, tmp_path):
    (tmp_path / "empty-run" / "checkpoints").mkdir(parents=True)
    p = run_cli(["eval", tmp_path / "empty-run", "--episodes", 1, "--seeds", 1])
    assert p.returncode != 0
    assert "no checkpoint found" in p.stderr and "empty-run" in p.stderr
    assert "Traceback" not in p.stderr


def test_eval_unknown_task_pattern_fails_clearly(run_cli, tiny_run, tmp_path):
    p = run_cli(["eval", tiny_run.ckpt, "--tasks", "nope/*", "--episodes", 1, "--seeds", 1, "--out", tmp_path / "x"])
    assert p.returncode != 0 and "matches no task" in p.stderr and "Traceback" not in p.stderr


@pytest.mark.parametrize("argv, needle", [
    (["eval-merge", "{tmp}/none", "--out", "{tmp}/merged"], "no online job results under"),
    (["analyze-report", "{tmp}"], "no analysis results"),
])
def test_merge_and_report_are_commands_of_their_own(argv, needle, tmp_path, capsys):
    """`eval-merge` and `analyze-report` are real commands: nothing to merge or report is one clean error line."""
    from flowdpt.cli import main
    assert main([a.format(tmp=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("flowdpt: error:") and needle in err[0]


# --------------------------------------------------------------------------------------------------- demo
def test_demo_quick_end_to_end(run_cli, tmp_path):
    """The whole pipeline in its smoke size (collect every built-in task, train, evaluate held-out tasks).
    The slowest test here: about 2 minutes on 2 free cores."""
    out = tmp_path / "demo"
    p = run_cli(["demo", "--quick", "--out", out], timeout=900, check=0)
    res = json.loads((out / "results.json").read_text())
    assert res["quick"] is True
    assert {t["family"] for t in res["table"]} == {"point-goal", "linear-lqr"}
    assert len(res["checks"]) == 7 and all(isinstance(v, bool) for v in res["checks"].values())
    assert {r["prompt_size"] for r in res["records"]["offline_no_context"]} == {0}
    assert all("context_free_fails" in row for row in res["table"])
    assert _is_png(out / "online.png") and _is_png(out / "offline.png")
    assert (out / "run" / "checkpoints" / "latest").exists()
    assert "offline_prompted" in p.stdout and "[collect]" in p.stdout and "[evaluate]" in p.stdout
    held = {r["task"] for r in res["records"]["online"]}
    from flowdpt.tasks import get_task
    assert held and all(get_task(t).split == "test" for t in held)
