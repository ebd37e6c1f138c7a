"""The reproduction pipeline: recipes, dry runs, sharding, resumable evaluation (a kill half-way), the report."""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from flowdpt.cli import main
from flowdpt.errors import FlowDPTError
from flowdpt.evaluation.jobs import EvalJob, batch_jobs, job_path, load_records
from flowdpt.experiments.recipe import Recipe, shipped_recipes
from flowdpt.experiments.reproduce import Reproduction, run
from flowdpt.shards import parse_shard, take_shard
from flowdpt.tasks import get_task

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", shipped_recipes())
def test_every_shipped_recipe_dry_runs(name, capsys):
    assert main(["reproduce", "--recipe", name, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "nothing is run" in out and "parameters" in out and "expected on" in out
    recipe = Recipe.load(name)
    for suite in recipe.suites:  # every suite of the recipe has a row
        assert suite in out
    if name == "cpu-kinetix":  # the suites' own prompt sizes and action mixes are named
        assert "offline prompt 512, citylearn: 729; action mix λ 10, industrial_benchmark: 0, controlgym: 0.1" in out
        assert re.search(r"\d+ evaluation jobs \(\d+ of them the own prompt with the mix, the rest the model "
                         r"alone\)", out)


def test_the_report_header_names_the_suites_own_prompt_sizes_and_action_mixes():
    from flowdpt.evaluation.report import _mix_sentence, suite_overrides
    budgets = {"a": {"prompt_size": 0, "retrieval_lambda": None}, "b": {"prompt_size": 729, "retrieval_lambda": 0.0},
               "c": {"prompt_size": 0, "retrieval_lambda": 0.1}, "d": {"prompt_size": 64}}  # d: an older results.json
    assert suite_overrides(budgets, "prompt_size") == "b: 729, d: 64"
    assert suite_overrides(budgets, "retrieval_lambda") == "b: 0, c: 0.1"  # 0 is a choice, None is unset
    assert "λ = 10 (b: 0, c: 0.1);" in _mix_sentence(10.0, "b: 0, c: 0.1")
    assert "λ = 0 (c: 0.1);" in _mix_sentence(0.0, "c: 0.1")  # mixing in one suite only
    assert "model alone" in _mix_sentence(0.0, "c: 0.1") and "predate" not in _mix_sentence(0.0, "c: 0.1")
    assert _mix_sentence(0.0, "") == ""  # no mix anywhere: no sentence


def test_shipped_recipes_are_the_documented_ones():
    assert {"cpu", "paper", "smoke"} <= set(shipped_recipes())
    cpu = Recipe.load("cpu")
    assert set(cpu.suites) == {"mujoco", "metaworld", "controlgym", "industrial_benchmark", "citylearn",
                               "metadrive", "sinergym"}
    assert Recipe.load("paper").expect.gpu_count > 0


def test_recipe_errors_name_the_field(tmp_path):
    p = tmp_path / "r.yaml"
    p.write_text("suites:\n  point-goal: {train_epsiodes: 3}\n")
    with pytest.raises(FlowDPTError, match=r"train_epsiodes.*suites\.point-goal"):
        Recipe.load(p)
    with pytest.raises(FlowDPTError, match="shipped recipes"):
        Recipe.load("no-such-recipe")
    for field, value in (("prompt_source", "expert"), ("prompt_select", "first")):
        p.write_text(f"eval: {{{field}: {value}}}\n")
        with pytest.raises(FlowDPTError, match=rf"eval\.{field} must be one of .*'{value}'"):
            Recipe.load(p)
    p.write_text("name: x\ndescription: probe: a lever\n")  # an unquoted colon: a YAML error, one line
    with pytest.raises(FlowDPTError, match=r"r\.yaml.*not valid YAML at line 2, column 19"):
        Recipe.load(p)


def test_recipe_base_merges_key_by_key(tmp_path):
    """``base``: the named recipe under this one, mappings merged key by key (a suite's budget, a domain share),
    anything else replaced; relative paths are the file's; a loop is an error that shows the chain."""
    cpu, kin = Recipe.load("cpu"), Recipe.load("cpu-kinetix")
    assert set(kin.suites) == set(cpu.suites) | {"kinetix"}
    own = {"citylearn": {"prompt_size": 729}, "industrial_benchmark": {"retrieval_lambda": 0.0},
           "controlgym": {"retrieval_lambda": 0.1}, "sinergym": {"retrieval_lambda": 0.1}}
    assert all(kin.suites[s] == replace(cpu.suites[s], **own.get(s, {})) for s in cpu.suites)  # one key each
    assert kin.suites["industrial_benchmark"].retrieval_lambda == 0.0  # 0 set, the model alone; not unset
    assert kin.train.data.domain_share == {**cpu.train.data.domain_share, "kinetix": 2.5, "citylearn": 0.75,
                                           "mujoco": 3.0, "controlgym": 0.5, "sinergym": 0.25}
    assert (kin.train.data.late_windows, kin.train.steps, kin.train.model) == (0.3, 4500, cpu.train.model)
    assert kin.eval.retrieval_lambda == 10 and kin.eval.workers == cpu.eval.workers
    assert (kin.eval.prompt_source, kin.eval.prompt_select, kin.train.data.nearest_windows,
            kin.train.data.nearest_domains) == ("demonstrator", "auto", 0.3, ["metaworld", "kinetix"])
    assert (kin.train.data.augment, kin.train.data.augment_domains) == (0.5, ["kinetix"])
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "a.yaml").write_text("base: cpu\nsuites:\n  mujoco: {eval_seeds: 7}\n"
                                             "train: {steps: 10, model: {n_layers: 2}}\n")
    (tmp_path / "b.yaml").write_text("base: sub/a.yaml\nname: b\n")
    b = Recipe.load(tmp_path / "b.yaml")
    assert b.name == "b" and b.train.steps == 10 and b.train.model.n_layers == 2
    assert b.train.model.d_model == cpu.train.model.d_model and b.train.data == cpu.train.data
    assert b.suites["mujoco"].eval_seeds == 7 and b.suites["mujoco"].train_episodes == cpu.suites["mujoco"].train_episodes
    (tmp_path / "c.yaml").write_text("base: d.yaml\n")
    (tmp_path / "d.yaml").write_text("base: c.yaml\n")
    with pytest.raises(FlowDPTError, match=r"loops.*c\.yaml -> .*d\.yaml -> .*c\.yaml"):
        Recipe.load(tmp_path / "c.yaml")
    (tmp_path / "e.yaml").write_text("base: no-such-base\n")
    with pytest.raises(FlowDPTError, match="no-such-base"):
        Recipe.load(tmp_path / "e.yaml")


def test_shards_are_disjoint_and_cover_the_list():
    items = [f"t{i:02d}" for i in range(11)]
    parts = [take_shard(items, f"{k}/3") for k in (1, 2, 3)]
    assert sorted(sum(parts, [])) == items
    assert all(not set(a) & set(b) for i, a in enumerate(parts) for b in parts[i + 1:])
    assert take_shard(list(reversed(items)), "2/3") == parts[1]  # order of the input does not matter
    assert parse_shard(None) is None
    for bad in ("0/3", "4/3", "a/b", "3"):
        with pytest.raises(FlowDPTError, match="--shard"):
            parse_shard(bad)


def test_a_missing_suite_is_skipped_with_one_line(capsys):
    recipe = Recipe.from_dict({"suites": {"point-goal": {"tasks": "point-goal/angle-00*"},
                                          "humenv": {}}})
    rep = Reproduction(recipe, "unused")
    assert rep.suites == ["point-goal"]
    assert "skipping suite humenv: humenv is not installed" in capsys.readouterr().out


def test_a_registered_plugin_family_needs_no_package_of_its_name(capsys):
    """A suite with runnable registered tasks and no SUITE_PACKAGES entry runs (its name need not be a module);
    a suite with metadata-only rows or no tasks at all still needs the package of its name."""
    from flowdpt.experiments.reproduce import missing_package
    from flowdpt.tasks import register_family
    pg = get_task("point-goal/angle-000.0")
    register_family("tiny-no-module", [dict(name="t0", group="tiny-no-module", split="train", obs_dim=2,
                                            action_dim=2, episode_length=4)], pg.make_env_fn, pg.make_demonstrator_fn)
    assert missing_package("tiny-no-module", Recipe.from_dict({"suites": {"tiny-no-module": {}}}).suites["tiny-no-module"]) is None
    rep = Reproduction(Recipe.from_dict({"suites": {"tiny-no-module": {}, "humenv": {}, "no-such-suite": {}}}), "unused")
    assert rep.suites == ["tiny-no-module"]
    out = capsys.readouterr().out
    assert "skipping suite humenv: humenv is not installed" in out
    assert "skipping suite no-such-suite: no-such-suite is not installed" in out


def test_only_suites_keeps_the_recipe_and_gives_new_suites_the_default_budget():
    from flowdpt.experiments.recipe import SuiteBudget
    kin = Recipe.load("cpu-kinetix")
    mine = kin.only_suites("my-family, kinetix,my-family")
    assert list(mine.suites) == ["my-family", "kinetix"]
    assert mine.suites["my-family"] == SuiteBudget() and mine.suites["kinetix"] == kin.suites["kinetix"]
    assert (mine.eval, mine.collect, mine.name) == (kin.eval, kin.collect, kin.name)
    assert (mine.train.steps, mine.train.model, mine.train.optim) == (kin.train.steps, kin.train.model, kin.train.optim)
    # the per-domain levers keep the suites that remain: Kinetix's share, retrieval and augmentation, not Meta-World's
    assert mine.train.data.domain_share == {"kinetix": kin.train.data.domain_share["kinetix"]}
    assert (mine.train.data.nearest_domains, mine.train.data.augment_domains) == (["kinetix"], ["kinetix"])
    assert mine.train.data.nearest_windows == kin.train.data.nearest_windows and mine.train.data.augment == 0.5
    alone = kin.only_suites("point-goal").train.data
    assert alone.domain_share is None and alone.late_windows == kin.train.data.late_windows
    assert (alone.nearest_windows, alone.nearest_domains, alone.augment, alone.augment_domains) == (0, None, 0, None)
    assert "metaworld" in kin.suites and mine.suites["kinetix"] is not kin.suites["kinetix"]  # a copy
    assert list(kin.only_suites(["mujoco"]).suites) == ["mujoco"]
    # a domain whose selected tasks are all held out trains nothing: its share goes, as the sampler requires
    kin.train.data.domain_share = {"controlgym": 0.5, "controlgym-perturbed": 0.5}
    kin.suites["controlgym"].tasks = "controlgym/*,controlgym-perturbed/*-s100*"
    assert kin.only_suites("controlgym").train.data.domain_share == {"controlgym": 0.5}
    for empty in ("", " , ", []):
        with pytest.raises(FlowDPTError, match="--suites needs at least one suite name"):
            kin.only_suites(empty)


def test_eval_jobs_have_distinct_keys_and_the_other_prompt_is_another_task():
    recipe = Recipe.load("smoke")
    rep = Reproduction(recipe, "unused")
    jobs = rep.jobs()
    keys = [j.key for j in jobs]
    assert len(keys) == len(set(keys))
    other = [j for j in jobs if j.label == "other"]
    assert other and all(j.prompt_task and j.prompt_task != j.task for j in other)
    empty = [j for j in jobs if j.label == "empty"]
    held_out = {j.task for j in jobs if j.label == "own" and get_task(j.task).split == "test"}
    assert {j.task for j in empty} == held_out and all(j.prompt_size == 0 for j in empty)
    with pytest.raises(FlowDPTError, match="prompt_size >= 0"):
        EvalJob("point-goal/angle-000.0", "offline", 1, 1, -1)
    recipe.eval.prompt_source = "demonstrator"  # the recipe's prompt source reaches every prompted job
    prompted = [j for j in Reproduction(recipe, "unused").jobs() if j.prompt_size]
    assert prompted and {j.prompt_source for j in prompted} == {"demonstrator"}


def test_a_suite_prompt_size_overrides_the_recipe_one_for_its_prompted_jobs():
    recipe = Recipe.from_dict({"suites": {"point-goal": {"tasks": "point-goal/angle-00*", "prompt_size": 40},
                                          "linear-lqr": {"tasks": "linear-lqr/*"}},
                               "eval": {"prompt_size": 16}})
    jobs = Reproduction(recipe, "unused").jobs()
    sizes = {(j.task.split("/")[0], j.label, j.prompt_size) for j in jobs if j.mode == "offline"}
    assert {k for s, lab, k in sizes if s == "point-goal" and lab != "empty"} == {40}
    assert {k for s, lab, k in sizes if s == "linear-lqr" and lab != "empty"} == {16}
    assert {k for s, lab, k in sizes if lab == "empty"} == {0}
    assert {lab for s, lab, k in sizes if s == "point-goal"} == {"own", "other", "empty"}
    with pytest.raises(FlowDPTError, match="suites.point-goal: .*suite prompt_size must be >= 0.*got -5"):
        Recipe.from_dict({"suites": {"point-goal": {"prompt_size": -5}}})


def test_a_recipe_with_a_mix_runs_the_model_alone_and_the_mix_apart():
    """Where a suite's action mix is > 0 (its own ``retrieval_lambda``, else the recipe's), its own-prompt jobs
    run twice: as ``own``, the model alone (λ 0, since the run's agent mixes), and as ``mix``, with the mix.
    Online and other-prompt jobs are the model alone too (the mix reads an online agent's growing context);
    empty contexts have nothing to mix and keep their keys. A suite set to 0 runs no mix. With no λ anywhere
    the jobs are those of before: no ``mix`` job, no λ on any job or key."""
    smoke = Reproduction(Recipe.load("smoke"), "unused").jobs()
    assert {j.label for j in smoke} == {"online", "own", "other", "empty"}
    assert {j.retrieval_lambda for j in smoke} == {None} and not [j for j in smoke if re.search(r"__l[0-9]", j.key)]
    recipe = Recipe.load("smoke")
    recipe.eval.retrieval_lambda = 10.0
    recipe.suites["point-goal"].retrieval_lambda = 0.0
    jobs = Reproduction(recipe, "unused").jobs()
    lams = {(j.task.split("/")[0], j.label, j.retrieval_lambda) for j in jobs}
    assert {(s, lab) for s, lab, lam in lams if lab == "mix"} == {("linear-lqr", "mix")}
    assert {lam for s, lab, lam in lams if lab == "mix"} == {10.0}
    assert {lam for s, lab, lam in lams if lab in ("online", "own", "other")} == {0.0}
    assert {lam for s, lab, lam in lams if lab == "empty"} == {None}
    mix = [j for j in jobs if j.label == "mix"]  # the own-prompt jobs of the suite with a mix, once more
    assert [replace(j, label="own", retrieval_lambda=0.0) for j in mix] == \
        [j for j in jobs if j.label == "own" and j.task.startswith("linear-lqr")]
    assert [replace(j, retrieval_lambda=None) for j in jobs if j.label != "mix"] == smoke  # no other extra job
    own = next(j for j in jobs if j.label == "own" and j.task.startswith("point-goal"))
    assert "__l0__" in own.key and replace(own, retrieval_lambda=None).key == own.key.replace("__l0", "")
    with pytest.raises(FlowDPTError, match="suites.point-goal: .*suite retrieval_lambda must be >= 0.*got -1"):
        Recipe.from_dict({"suites": {"point-goal": {"retrieval_lambda": -1}}})
    with pytest.raises(FlowDPTError, match="job for 'point-goal/angle-000.0': retrieval_lambda must be >= 0"):
        replace(own, retrieval_lambda=-0.5)
    from flowdpt.evaluation.conditions import condition_jobs
    with pytest.raises(FlowDPTError, match="condition 'mix' needs mix_lambda > 0.*got 0"):
        condition_jobs(["point-goal/angle-000.0"], ("own", "mix"), prompt_size=4, episodes=1, seeds=1, mix_lambda=0)


def test_batches_share_group_and_condition_and_do_not_depend_on_job_order():
    from flowdpt.evaluation.jobs import batch_jobs
    jobs = Reproduction(Recipe.load("smoke"), "unused").jobs()
    batches = batch_jobs(jobs, max_tasks=3)
    assert sorted(j.key for b in batches for j in b) == sorted(j.key for j in jobs)  # each job once
    for b in batches:
        assert 1 <= len(b) <= 3
        assert len({get_task(j.task).group for j in b}) == 1
        assert len({(j.mode, j.label, j.prompt_size, j.episodes, j.seeds) for j in b}) == 1
    assert any(len(b) == 3 for b in batches)
    assert batch_jobs(list(reversed(jobs)), max_tasks=3) == batches
    with pytest.raises(FlowDPTError, match="batch size"):
        batch_jobs(jobs, max_tasks=0)


def test_tasks_run_in_one_batch_score_as_they_do_alone(trained):
    """run_batch (every env of several tasks through one forward per step) == run_episodes task by task."""
    from flowdpt.evaluation.rollout import run_batch, run_episodes
    from flowdpt.inference import Agent
    agent = Agent.load(trained / "train", device="cpu")
    tasks = [get_task(n) for n in ("point-goal/angle-000.0", "point-goal/angle-004.5", "point-goal/angle-009.0")]
    together = run_batch(agent, tasks, episodes=2, seeds=2, seed0=5)
    for t, ret in zip(tasks, together):
        np.testing.assert_allclose(ret, run_episodes(agent, t, episodes=2, seeds=2, seed0=5), rtol=1e-5, atol=1e-5)


def test_an_empty_context_job_keeps_the_context_empty(trained):
    from flowdpt.evaluation.jobs import run_job
    from flowdpt.inference import Agent
    agent = Agent.load(trained / "train", device="cpu")
    job = EvalJob("point-goal/angle-004.5", "offline", 1, 2, 0, label="empty")
    recs = run_job(agent, job, str(trained / "data"))
    assert len(recs) == 2 and all(r["condition"] == "empty" and r["prompt_size"] == 0 for r in recs)
    assert agent.context(0)["observations"].shape == (0, 2) and agent.context(1)["rewards"].shape == (0,)


# ------------------------------------------------------------------------------ the smoke recipe, for real
@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """The smoke recipe's collect and train stages (real data, a real, tiny model)."""
    out = tmp_path_factory.mktemp("smoke") / "run"
    assert run(Recipe.load("smoke"), out, ["collect", "train"], progress=False) == 0
    return out


def _evaluate(src: Path, dst: Path, *extra: str) -> subprocess.Popen:
    """The evaluate stage in its own process (so that it can be killed), on a copy of data/ and train/."""
    if not dst.exists():
        dst.mkdir(parents=True)
        for d in ("data", "train"):
            shutil.copytree(src / d, dst / d)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, "-m", "flowdpt.cli", "reproduce", "--recipe", "smoke", "--out", str(dst),
                             "--stage", "evaluate", "--no-progress", *extra], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)


def test_killed_evaluation_resumes_to_the_same_results(trained, tmp_path):
    whole = _evaluate(trained, tmp_path / "whole")
    assert whole.wait(timeout=600) == 0, whole.stdout.read()
    reference = json.loads((tmp_path / "whole" / "results.json").read_text())
    total = len(list((tmp_path / "whole" / "eval" / "jobs").glob("*.json")))

    killed = _evaluate(trained, tmp_path / "killed")
    jobs_dir = tmp_path / "killed" / "eval" / "jobs"
    deadline = time.time() + 600
    while time.time() < deadline and len(list(jobs_dir.glob("*.json"))) < total // 3:
        time.sleep(0.05)
    os.killpg(killed.pid, signal.SIGKILL)  # the whole group, its evaluation workers too (as SLURM or Ctrl-C would)
    killed.wait()
    time.sleep(0.5)
    done = len(list(jobs_dir.glob("*.json")))
    assert 0 < done < total, f"the kill should land half-way, {done} of {total} jobs were done"
    assert not (tmp_path / "killed" / "results.json").exists()

    again = _evaluate(trained, tmp_path / "killed")
    out = again.communicate(timeout=600)[0]
    assert again.returncode == 0, out
    assert f"{total - done} job(s) run, {done} already done" in out
    assert json.loads((tmp_path / "killed" / "results.json").read_text()) == reference

    # a kill between two of one batch's writes: the batch reruns whole (one batched rollout), but only its
    # jobs without a result count as run, and the result it wrote is kept as it was
    rep = Reproduction(Recipe.load("smoke"), trained)
    eval_dir = tmp_path / "whole" / "eval"
    batch = next(b for b in batch_jobs(rep.jobs(), rep.recipe.eval.batch_tasks) if len(b) > 1)
    kept = job_path(eval_dir, batch[0])
    before = (kept.read_bytes(), kept.stat().st_mtime_ns)
    for j in batch[1:]:
        job_path(eval_dir, j).unlink()
    (tmp_path / "whole" / "results.json").unlink()
    again = _evaluate(trained, tmp_path / "whole")
    out = again.communicate(timeout=600)[0]
    assert again.returncode == 0, out
    assert f"{len(batch) - 1} job(s) run, {total - len(batch) + 1} already done" in out
    assert (kept.read_bytes(), kept.stat().st_mtime_ns) == before
    assert json.loads((tmp_path / "whole" / "results.json").read_text()) == reference


def test_sharded_evaluation_merges_to_the_whole(trained, tmp_path):
    for k in (1, 2):
        p = _evaluate(trained, tmp_path / f"shard{k}", "--shard", f"{k}/2")
        assert p.wait(timeout=600) == 0, p.stdout.read()
        assert not (tmp_path / f"shard{k}" / "results.json").exists()
    rep = Reproduction(Recipe.load("smoke"), trained)
    merged = load_records([tmp_path / "shard1" / "eval", tmp_path / "shard2" / "eval"], rep.jobs())
    whole = _evaluate(trained, tmp_path / "whole")
    assert whole.wait(timeout=600) == 0
    assert merged == load_records(tmp_path / "whole" / "eval", rep.jobs())
    with pytest.raises(FlowDPTError, match="have no result"):
        load_records(tmp_path / "shard1" / "eval", rep.jobs())


def test_report_is_rebuilt_from_results_alone(trained, tmp_path):
    out = tmp_path / "rep"
    p = _evaluate(trained, out)
    assert p.wait(timeout=600) == 0
    assert run(Recipe.load("smoke"), out, ["report"], progress=False) == 0
    text = (out / "report.md").read_text()
    for needle in ("| point-goal | test |", "| linear-lqr | train |", "Context gain per held-out task", "own − empty",
                   "gain vs other", "online_test.png",
                   "domains_test.png"):
        assert needle in text
    assert "Training loss by context size" in text  # from the training log's per-group context curve
    for png in ("online_train.png", "online_test.png", "domains_train.png", "domains_test.png", "context_curve.png"):
        assert (out / png).stat().st_size > 5000
    timings = json.loads((out / "timings.json").read_text())
    assert set(timings["stages"]) == {"evaluate", "report"}


def test_the_report_states_the_model_alone_and_the_mix_in_a_column_of_its_own(trained, tmp_path):
    """A recipe with a mix, evaluated for real on the smoke checkpoint: results.json keeps the model alone
    (own, other, online) and the own prompt with the mix, apart; the headline table has the model alone in its
    columns and the mix in its own. An older results.json (its own prompts mixed, no ``mix`` records: as
    such a run wrote it) shows the model-alone cells as missing, and one without any mix has no mix column."""
    from flowdpt.evaluation.report import _table, summarize_reproduction, write_report
    recipe = Recipe.load("smoke").only_suites(["point-goal"])
    b = recipe.suites["point-goal"]
    b.eval_train_tasks, b.eval_seeds, b.online_episodes, b.offline_episodes = 1, 1, 1, 1
    recipe.eval.retrieval_lambda, recipe.eval.workers = 10.0, 1
    out = tmp_path / "mix"
    for d in ("data", "train"):
        shutil.copytree(trained / d, out / d)
    assert run(recipe, out, ["evaluate"], progress=False) == 0
    res = json.loads((out / "results.json").read_text())
    by = {c: sorted((r["task"], r["seed"], r["episode"], r["raw"]) for r in res["records"] if r["condition"] == c)
          for c in ("own", "mix", "other", "empty", "online")}
    assert all(by.values()) and [x[:3] for x in by["mix"]] == [x[:3] for x in by["own"]]
    assert by["mix"] != by["own"]  # the mix acted: λ 10 reached its jobs, and not the model-alone ones
    text = write_report(res, out).read_text()
    head = next(x for x in text.splitlines() if x.startswith("| suite |")).split(" | ")
    assert head.index("own prompt + retrieval mix") == head.index("gain vs empty") + 1
    rows = {r["split"]: r for r in summarize_reproduction(res)["rows"]}
    assert set(rows) == {"train", "test"} and all(r["mix_lambda"] == 10.0 for r in rows.values())
    assert all(r["offline"] is not None and r["offline_mix"] is not None for r in rows.values())
    assert "gain_other" in rows["test"] and "model alone" in text and "predate" not in text

    old = {**res, "records": [{**r, "condition": "own"} if r["condition"] == "mix" else r for r in res["records"]
                              if r["condition"] != "own"]}  # what the code before the model-alone jobs wrote
    legacy = summarize_reproduction(old)
    assert legacy["legacy"]
    for r in legacy["rows"]:  # the mixed own prompts fill the mix column; the model-alone cells are missing
        assert r["offline_mix"].iqm == rows[r["split"]]["offline_mix"].iqm
        assert all(r.get(k) is None for k in ("offline", "offline_other", "online_first", "gain_other"))
    (tmp_path / "old").mkdir()
    assert "predate the model-alone jobs" in write_report(old, tmp_path / "old").read_text()

    alone = {**res, "retrieval_lambda": 0.0, "records": [r for r in res["records"] if r["condition"] != "mix"]}
    assert "retrieval mix" not in _table(summarize_reproduction(alone)["rows"])  # no mix: no column


def test_process_envs_match_in_process_envs(trained):
    """The worker-process path (MetaDrive's) gives the same returns as stepping envs here."""
    from flowdpt.evaluation.rollout import run_episodes
    from flowdpt.inference import Agent
    agent = Agent.load(trained / "train", device="cpu")
    task = get_task("point-goal/angle-004.5")
    here = run_episodes(agent, task, episodes=2, seeds=2, seed0=3, processes=False)
    there = run_episodes(agent, task, episodes=2, seeds=2, seed0=3, processes=True)
    np.testing.assert_allclose(here, there, rtol=1e-6)


def test_eval_reports_the_context_gain_against_both_controls(trained, tmp_path, capsys):
    out = tmp_path / "ev"
    assert main(["eval", str(trained / "train"), "--mode", "offline", "--tasks", "test", "--episodes", "1",
                 "--seeds", "1", "--prompt-source", "dataset", "--data", str(trained / "data"), "--other-prompt",
                 "--empty-context", "--out", str(out)]) == 0
    assert "context gain" in capsys.readouterr().out
    res = json.loads((out / "results.json").read_text())
    assert set(res["context_gain"]) == {r["task"] for r in res["records"]}
    for t, g in res["context_gain"].items():
        assert g["gain_other"] == pytest.approx(g["own"] - g["other"])
        assert g["gain_empty"] == pytest.approx(g["own"] - g["empty"])
    assert all(r["prompt_task"] != r["task"] for r in res["records_other"])
    assert all(r["prompt_size"] == 0 and r["condition"] == "empty" for r in res["records_empty"])
    assert all(r["prompt_task"] == r["task"] for r in res["records"])


def test_eval_steps_reach_the_agent_of_every_worker(trained):
    """`flowdpt eval --steps N` sets the Heun steps of the agent each job runs with (in-process and in workers)."""
    from flowdpt.evaluation import jobs
    jobs._init_worker(str(trained / "train"), "cpu", 0, (), 0, steps=3)
    assert jobs._AGENT.steps == 3
    jobs._init_worker(str(trained / "train"), "cpu", 0, (), 0)
    assert jobs._AGENT.steps == jobs._AGENT.model.cfg.flow_steps
    jobs._init_worker(str(trained / "train"), "cpu", 0, (), 0, acting={"retrieval_lambda": 2.0,
                                                                      "prompt_select": "nearest"})
    assert (jobs._AGENT.retrieval_lambda, jobs._AGENT.prompt_select) == (2.0, "nearest")
