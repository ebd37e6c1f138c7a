"""``flowdpt ablate ad``: one micro run end to end (DPT and AD on the same data and budget, online over 10
episodes), the report rebuilt from its JSON alone, and the ``--dpt CKPT`` arm."""
import json
import shutil

import pytest

from flowdpt import ablation_ad
from flowdpt.cli import main
from flowdpt.errors import FlowDPTError
from flowdpt.tasks import point_goal

MICRO_MODEL = """
model: {n_layers: 1, n_heads: 2, d_model: 32, d_ff: 64, obs_emb: 15, act_emb: 15, rew_emb: 2, context_len: 16,
        flow_steps: 4}
optim: {lr: 1.0e-3}
batch_size: 4
"""
MICRO_BUDGET = {"collect_episodes": 3, "eval_episodes": 10, "eval_seeds": 2, "offline_episodes": 1}


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_micro_ad_ablation_compares_both_arms_and_reports_from_json(tmp_path, capsys):
    cfg = tmp_path / "micro.yaml"
    cfg.write_text(MICRO_MODEL)
    out = tmp_path / "abl"
    kw = dict(steps=3, seed=1, config=str(cfg), progress=False, budget=MICRO_BUDGET)
    res = ablation_ad.run_ad_ablation(out, **kw)
    held = res["config"]["held_out"]
    assert len(held) == point_goal.N_TEST
    train = res["config"]["train"]
    assert {a: train[a]["model"]["layout"] for a in ablation_ad.ARMS} == {"dpt": "paper", "ad": "ad"}
    same = lambda t: (t["steps"], t["batch_size"], t["seed"], t["data"], t["model"]["head"],  # noqa: E731
                      t["model"]["context_len"])
    assert same(train["dpt"]) == same(train["ad"]) == (3, 4, 1, train["ad"]["data"], "flow", 16)
    for a in ablation_ad.ARMS:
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
    res2 = ablation_ad.run_ad_ablation(out2, dpt=res["arms"]["dpt"]["checkpoint"], progress=False,
                                       budget=MICRO_BUDGET, stages=["train"])
    assert not (out2 / "dpt").exists() and res2["arms"]["dpt"]["checkpoint"] == res["arms"]["dpt"]["checkpoint"]
    t2 = res2["config"]["train"]
    assert same(t2["ad"]) == same(t2["dpt"]) == same(train["dpt"]) and t2["ad"]["model"]["layout"] == "ad"
    with pytest.raises(FlowDPTError, match="AD checkpoint"):
        ablation_ad.run_ad_ablation(tmp_path / "x", dpt=res2["arms"]["ad"]["checkpoint"], budget=MICRO_BUDGET)

    # the report comes back from the JSON alone: no data, checkpoint or evaluation files needed
    for d in ("data", "dpt", "ad", "eval"):
        shutil.rmtree(out / d)
    for f in files:
        (out / f).unlink()
    assert main(["ablate", "ad", "--out", str(out), "--stage", "report"]) == 0
    assert (out / "ad.md").read_text() == md and all((out / f).exists() for f in files)
    assert "AD: online IQM episodes 8-10" in capsys.readouterr().out
    with pytest.raises(FlowDPTError, match="another --out"):
        ablation_ad.run_ad_ablation(out, **{**kw, "steps": 4})
    with pytest.raises(FlowDPTError, match="does not exist"):
        ablation_ad.write_report(tmp_path / "nothing-here")
    assert json.loads((out / "ad.json").read_text())["config"]["steps"] == 3
