"""A rerun of ``flowdpt reproduce`` into a used folder with another recipe: stale stages rerun, data changes refuse."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from flowdpt.errors import FlowDPTError
from flowdpt.experiments.recipe import Recipe
from flowdpt.experiments.reproduce import STAGES, run, stage_inputs
from flowdpt.experiments.stages import plan_reruns

TINY = {"name": "tiny",
        "suites": {"point-goal": {"tasks": "point-goal/angle-00[04]*", "train_episodes": 3, "test_episodes": 1,
                                  "score_episodes": 1, "eval_seeds": 1, "online_episodes": 1}},
        "collect": {"workers": 1},
        "train": {"model": {"n_layers": 1, "n_heads": 1, "d_model": 16, "d_ff": 32, "obs_emb": 7, "act_emb": 7,
                            "rew_emb": 2, "context_len": 8},
                  "data": {"obs_norm": "group"}, "batch_size": 4, "steps": 2, "save_every": 2, "threads": 1},
        "eval": {"workers": 1}}


def recipe(**changes) -> Recipe:
    d = json.loads(json.dumps(TINY))
    for path, value in changes.items():
        *head, last = path.split("__")
        node = d
        for k in head:
            node = node.setdefault(k.replace("_", "-") if k == "point_goal" else k, {})
        node[last] = value
    return Recipe.from_dict(d)


def test_a_changed_eval_section_makes_evaluate_stale_and_nothing_before_it():
    a, b = recipe(), recipe(eval__seed=1, suites__point_goal__eval_seeds=2)
    old, new = stage_inputs(a, ["point-goal"]), stage_inputs(b, ["point-goal"])
    assert old["collect"] == new["collect"] and old["train"] == new["train"]
    assert plan_reruns(Path("X"), old, new, STAGES, STAGES) == {
        "evaluate": ["eval.seed: 0 -> 1", "suites.point-goal.eval_seeds: 1 -> 2"]}
    # fields that change no number are not inputs
    c = recipe(eval__workers=4, train__threads=2, train__log_every=1, collect__workers=2)
    assert stage_inputs(c, ["point-goal"]) == old
    with pytest.raises(FlowDPTError, match=r"run the evaluate stage before report"):
        plan_reruns(Path("X"), old, new, ["report"], STAGES)
    assert plan_reruns(Path("X"), old, new, ["train"], STAGES) == {}  # nothing it runs is stale


def test_a_rerun_with_another_recipe_retrains_from_scratch_and_refuses_data_changes(tmp_path, capsys):
    out = tmp_path / "run"
    assert run(recipe(), out, ["collect", "train"], progress=False) == 0
    ck = out / "train" / "checkpoints"
    assert sorted(p.name for p in ck.iterdir() if p.name.startswith("step-")) == ["step-0000002"]
    old_weights = (ck / "step-0000002" / "model.safetensors").read_bytes()
    capsys.readouterr()

    assert run(recipe(eval__seed=3), out, ["collect", "train"], progress=False) == 0  # eval not run: not stale
    text = capsys.readouterr().out
    assert "recipe changed" not in text and "[train] done already" in text

    assert run(recipe(train__steps=4, train__optim={"lr": 1e-3}), out, ["collect", "train"], progress=False) == 0
    text = capsys.readouterr().out
    line = next(x for x in text.splitlines() if x.startswith("recipe changed"))
    assert "train.optim.lr, train.steps" in line and "rerunning train from scratch" in line, line
    assert "resumed from" not in text and "[collect] done already" in text  # the data kept, the old run not continued
    assert sorted(p.name for p in ck.iterdir() if p.name.startswith("step-")) == ["step-0000002", "step-0000004"]
    assert (ck / "step-0000002" / "model.safetensors").read_bytes() != old_weights  # the new run's own step 2
    rows = [json.loads(x) for x in (out / "train" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [4]  # the old run's rows went with it
    cfg = json.loads((out / "train" / "train_config.json").read_text())
    assert cfg["steps"] == 4 and cfg["optim"]["lr"] == 1e-3
    assert json.loads((out / "stages.json").read_text())["train"]["train.steps"] == 4

    assert run(recipe(train__steps=4, train__optim={"lr": 1e-3}), out, ["train"], progress=False) == 0
    assert "[train] done already" in capsys.readouterr().out  # the same recipe again: nothing redone

    before = {p: p.stat().st_mtime_ns for p in (out / "data").rglob("*") if p.is_file()}
    with pytest.raises(FlowDPTError) as e:
        run(recipe(train__steps=4, train__optim={"lr": 1e-3}, suites__point_goal__train_episodes=5), out,
            progress=False)
    msg = str(e.value)
    assert "\n" not in msg and "suites.point-goal.train_episodes: 3 -> 5" in msg and "another --out" in msg
    assert {p: p.stat().st_mtime_ns for p in (out / "data").rglob("*") if p.is_file()} == before

    with pytest.raises(FlowDPTError, match=r"train inputs changed .*train.steps: 4 -> 6.*run the train stage "
                                           r"before evaluate"):
        run(recipe(train__steps=6, train__optim={"lr": 1e-3}), out, ["evaluate"], progress=False)
