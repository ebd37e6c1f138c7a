"""``flowdpt ablate head``: one micro run end to end, its resume, and the report rebuilt from its JSON alone."""
import json

import numpy as np
import pytest

from flowdpt import ablation
from flowdpt.errors import FlowDPTError
from flowdpt.tasks import get_task
from flowdpt.tasks import detour

MICRO_MODEL = """
model: {n_layers: 1, n_heads: 2, d_model: 32, d_ff: 64, obs_emb: 15, act_emb: 15, rew_emb: 2, context_len: 16}
optim: {lr: 1.0e-3}
batch_size: 4
"""
MICRO_BUDGET = {"collect_episodes": 6, "eval_episodes": 1, "eval_seeds": 2, "belief_samples": 12}


def test_decision_state_stats_tell_modes_from_their_mean():
    task = get_task("detour/angle-140.6")
    env = task.make_env(0)
    demo = task.make_demonstrator(env)
    modes = np.stack([demo.action(np.asarray(detour.START), s) for s in (1, -1, 1, -1)])
    s = ablation.decision_state_stats(modes, task.params, detour.START, detour.STEP_SIZE)
    assert s == {"hit_share": 0.0, "left_share": 0.5, "right_share": 0.5}
    mean = np.repeat(modes[:2].mean(0, keepdims=True), 3, 0)
    assert ablation.decision_state_stats(mean, task.params, detour.START, detour.STEP_SIZE)["hit_share"] == 1.0


def test_head_configs_differ_in_the_head_only(tmp_path):
    a, b = (ablation.head_config(h, tmp_path, config=None, steps=77, seed=3).to_dict() for h in ablation.HEADS)
    assert (a["model"].pop("head"), b["model"].pop("head")) == ("flow", "gaussian")
    assert (a.pop("out_dir"), b.pop("out_dir")) == (str(tmp_path / "flow"), str(tmp_path / "gaussian"))
    assert a == b and a["steps"] == 77 and a["seed"] == 3


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_micro_ablation_resumes_and_reports_from_json(tmp_path):
    cfg = tmp_path / "micro.yaml"
    cfg.write_text(MICRO_MODEL)
    out = tmp_path / "abl"
    kw = dict(steps=6, seed=1, config=str(cfg), progress=False, budget=MICRO_BUDGET)
    res = ablation.run_head_ablation("detour", out, **kw)
    held = res["config"]["held_out"]
    assert len(held) == detour.N_TEST
    t = res["config"]["train"]
    assert t["flow"]["model"]["head"] == "flow" and t["gaussian"]["model"]["head"] == "gaussian"
    for h in ablation.HEADS:
        off = res["heads"][h]["offline"]
        assert set(off) == {"own", "empty"} and set(off["own"]["per_task"]) == set(held)
        assert off["own"]["iqm"]["low"] <= off["own"]["iqm"]["iqm"] <= off["own"]["iqm"]["high"]
        q = res["heads"][h]["belief"]["tasks"][held[0]]["queries"][0]
        assert np.allclose(q["observation"], detour.START)  # the decision state
        assert set(q["by_size"]) == {"0", "16"} and len(q["by_size"]["16"]["actions"]) == 12
    acc = res["acceptance"]
    assert acc["difference"] == pytest.approx(acc["flow_iqm"] - acc["gaussian_iqm"])
    files = ["ablation.md", "ablation_iqm.png", "ablation_belief.png"]
    md = (out / "ablation.md").read_text()
    assert all((out / f).stat().st_size > 0 for f in files) and "| flow |" in md and "| gaussian |" in md

    # the report comes back from the JSON alone: no checkpoint, data or evaluation files needed
    for d in ("data", "flow", "gaussian", "eval"):
        for p in sorted((out / d).rglob("*"), reverse=True):
            p.unlink() if p.is_file() else p.rmdir()
        (out / d).rmdir()
    for f in files:
        (out / f).unlink()
    ablation.run_head_ablation("detour", out, stages=["report"])
    assert (out / "ablation.md").read_text() == md and all((out / f).exists() for f in files)
    with pytest.raises(FlowDPTError, match="another --out"):
        ablation.run_head_ablation("detour", out, **{**kw, "steps": 7})


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_rerun_skips_finished_training(tmp_path, capsys):
    cfg = tmp_path / "micro.yaml"
    cfg.write_text(MICRO_MODEL)
    out = tmp_path / "abl"
    kw = dict(steps=4, seed=0, config=str(cfg), progress=False, budget=MICRO_BUDGET)
    ablation.run_head_ablation("detour", out, stages=["collect", "train"], **kw)
    marks = {h: (out / h / "ablation_done.json").stat().st_mtime_ns for h in ablation.HEADS}
    capsys.readouterr()
    res = ablation.run_head_ablation("detour", out, stages=["train"], **kw)
    printed = capsys.readouterr().out
    assert all(f"[train] {h}: done" in printed for h in ablation.HEADS), printed
    assert marks == {h: (out / h / "ablation_done.json").stat().st_mtime_ns for h in ablation.HEADS}
    assert json.loads((out / "ablation.json").read_text())["heads"]["flow"]["checkpoint"] == \
        res["heads"]["flow"]["checkpoint"]
    with pytest.raises(FlowDPTError, match="report"):
        ablation.write_report(tmp_path / "nothing-here")
