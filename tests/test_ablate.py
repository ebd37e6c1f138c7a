"""``flowdpt ablate head|ad``: a micro run of each end to end, its resume, the report rebuilt from its JSON alone,
and for ``ad`` the ``--dpt CKPT`` arm (DPT and AD on the same data and budget, online over 10 episodes)."""
import json
import shutil

import numpy as np
import pytest

from flowdpt.cli import main
from flowdpt.errors import FlowDPTError
from flowdpt.experiments import ablate
from flowdpt.tasks import detour, get_task, point_goal

MICRO_MODEL = """
model: {n_layers: 1, n_heads: 2, d_model: 32, d_ff: 64, obs_emb: 15, act_emb: 15, rew_emb: 2, context_len: 16,
        flow_steps: FLOW_STEPS}
optim: {lr: 1.0e-3}
batch_size: 4
"""
HEAD_BUDGET = {"collect_episodes": 6, "eval_episodes": 1, "eval_seeds": 2, "belief_samples": 12}
AD_BUDGET = {"collect_episodes": 3, "eval_episodes": 10, "eval_seeds": 2, "offline_episodes": 1}


def micro(tmp_path, steps: int, seed: int, budget: dict, flow_steps: int = 32):
    """The ablation folder and the keywords of a micro run: a 1-layer model, a few steps, a tiny budget."""
    cfg = tmp_path / "micro.yaml"
    cfg.write_text(MICRO_MODEL.replace("FLOW_STEPS", str(flow_steps)))
    return tmp_path / "abl", dict(steps=steps, seed=seed, config=str(cfg), progress=False, budget=budget)


def test_decision_state_stats_tell_modes_from_their_mean():
    task = get_task("detour/angle-140.6")
    env = task.make_env(0)
    demo = task.make_demonstrator(env)
    modes = np.stack([demo.action(np.asarray(detour.START), s) for s in (1, -1, 1, -1)])
    s = ablate.decision_state_stats(modes, task.params, detour.START, detour.STEP_SIZE)
    assert s == {"hit_share": 0.0, "left_share": 0.5, "right_share": 0.5}
    mean = np.repeat(modes[:2].mean(0, keepdims=True), 3, 0)
    assert ablate.decision_state_stats(mean, task.params, detour.START, detour.STEP_SIZE)["hit_share"] == 1.0


def test_head_configs_differ_in_the_head_only(tmp_path):
    a, b = (ablate.head_config(h, tmp_path, config=None, steps=77, seed=3).to_dict() for h in ablate.HEADS)
    assert (a["model"].pop("head"), b["model"].pop("head")) == ("flow", "gaussian")
    assert (a.pop("out_dir"), b.pop("out_dir")) == (str(tmp_path / "flow"), str(tmp_path / "gaussian"))
    assert a == b and a["steps"] == 77 and a["seed"] == 3


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_micro_ablation_resumes_and_reports_from_json(tmp_path):
    out, kw = micro(tmp_path, steps=6, seed=1, budget=HEAD_BUDGET)
    res = ablate.run_head_ablation("detour", out, **kw)
    held = res["config"]["held_out"]
    assert len(held) == detour.N_TEST
    t = res["config"]["train"]
    assert t["flow"]["model"]["head"] == "flow" and t["gaussian"]["model"]["head"] == "gaussian"
    for h in ablate.HEADS:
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
    ablate.run_head_ablation("detour", out, stages=["report"])
    assert (out / "ablation.md").read_text() == md and all((out / f).exists() for f in files)
    with pytest.raises(FlowDPTError, match="another --out"):
        ablate.run_head_ablation("detour", out, **{**kw, "steps": 7})


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_rerun_skips_finished_training(tmp_path, capsys):
    out, kw = micro(tmp_path, steps=4, seed=0, budget=HEAD_BUDGET)
    ablate.run_head_ablation("detour", out, stages=["collect", "train"], **kw)
    final = {h: out / h / "checkpoints" / "step-0000004" / "model.safetensors" for h in ablate.HEADS}
    marks = {h: p.stat().st_mtime_ns for h, p in final.items()}
    capsys.readouterr()
    res = ablate.run_head_ablation("detour", out, stages=["train"], **kw)
    printed = capsys.readouterr().out
    assert all(f"[train {h}] done already" in printed for h in ablate.HEADS), printed
    assert marks == {h: p.stat().st_mtime_ns for h, p in final.items()}  # not trained, nor saved, again
    assert json.loads((out / "ablation.json").read_text())["heads"]["flow"]["checkpoint"] == \
        res["heads"]["flow"]["checkpoint"]
    with pytest.raises(FlowDPTError, match="report"):
        ablate.write_head_report(tmp_path / "nothing-here")


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_micro_ad_ablation_compares_both_arms_and_reports_from_json(tmp_path, capsys):
    out, kw = micro(tmp_path, steps=3, seed=1, budget=AD_BUDGET, flow_steps=4)
    res = ablate.run_ad_ablation(out, **kw)
    held = res["config"]["held_out"]
    assert len(held) == point_goal.N_TEST
    train = res["config"]["train"]
    assert {a: train[a]["model"]["layout"] for a in ablate.ARMS} == {"dpt": "paper", "ad": "ad"}
    same = lambda t: (t["steps"], t["batch_size"], t["seed"], t["data"], t["model"]["head"],  # noqa: E731
                      t["model"]["context_len"])
    assert same(train["dpt"]) == same(train["ad"]) == (3, 4, 1, train["ad"]["data"], "flow", 16)
    for a in ablate.ARMS:
        on = res["arms"][a]["online"]
        assert set(on["curve"]) == {str(e) for e in range(1, 11)} and on["late_episodes"] == [8, 10]
        assert on["late"]["low"] <= on["late"]["iqm"] <= on["late"]["high"]
        assert set(on["per_task"]) == set(held) == set(res["arms"][a]["offline"]["per_task"])
        online = [r for r in res["arms"][a]["records"] if r["condition"] == "online"]
        assert len(online) == len(held) * 2 * 10
    files = ["ad.md", "ad_online.png"]
    md = (out / "ad.md").read_text()
    assert all((out / f).stat().st_size > 0 for f in files) and "| AD |" in md and "| DPT |" in md

    # --dpt: the DPT arm is a given checkpoint, AD trains with its config (its data, model, steps and seed)
    out2 = tmp_path / "given"
    res2 = ablate.run_ad_ablation(out2, dpt=res["arms"]["dpt"]["checkpoint"], progress=False,
                                       budget=AD_BUDGET, stages=["train"])
    assert not (out2 / "dpt").exists() and res2["arms"]["dpt"]["checkpoint"] == res["arms"]["dpt"]["checkpoint"]
    t2 = res2["config"]["train"]
    assert same(t2["ad"]) == same(t2["dpt"]) == same(train["dpt"]) and t2["ad"]["model"]["layout"] == "ad"
    with pytest.raises(FlowDPTError, match="AD checkpoint"):
        ablate.run_ad_ablation(tmp_path / "x", dpt=res2["arms"]["ad"]["checkpoint"], budget=AD_BUDGET)

    # the report comes back from the JSON alone: no data, checkpoint or evaluation files needed
    for d in ("data", "dpt", "ad", "eval"):
        shutil.rmtree(out / d)
    for f in files:
        (out / f).unlink()
    assert main(["ablate", "ad", "--out", str(out), "--stage", "report"]) == 0
    assert (out / "ad.md").read_text() == md and all((out / f).exists() for f in files)
    assert "AD: online IQM episodes 8-10" in capsys.readouterr().out
    with pytest.raises(FlowDPTError, match="another --out"):
        ablate.run_ad_ablation(out, **{**kw, "steps": 4})
    with pytest.raises(FlowDPTError, match="does not exist"):
        ablate.write_ad_report(tmp_path / "nothing-here")
    assert json.loads((out / "ad.json").read_text())["config"]["steps"] == 3
