"""``--dry-run``: what a recipe will do and how long it should take, without running any of it."""
from __future__ import annotations

from collections import Counter, defaultdict
from typing import Any

from .reproduce import eval_jobs, missing_package, suite_tasks
from .recipe import Recipe


def model_params(recipe: Recipe, groups: dict[str, list[int]]) -> int:
    import torch
    from ..model import FlowDPT
    cfg = type(recipe.train.model).from_dict({**recipe.train.model.to_dict(), "groups": groups})
    with torch.device("meta"):
        return FlowDPT(cfg).num_params()


def plan(recipe: Recipe) -> dict[str, Any]:
    """Tasks, episodes, transitions (an upper bound), model size, steps and each stage's expected wall time."""
    rows, groups, suites, collect_s = [], {}, [], 0.0
    for s, b in recipe.suites.items():
        why = missing_package(s, b)
        tr, te = suite_tasks(s, b, "train"), suite_tasks(s, b, "test")
        groups.update({t.group: [t.obs_dim, t.action_dim] for t in tr + te})
        trans = sum(b.train_episodes * (t.episode_length or 1000) for t in tr) + \
            sum(b.test_episodes * (t.episode_length or 1000) for t in te)
        scoring = sum(2 * b.score_episodes * (t.episode_length or 1000) for t in tr + te)
        c_s = (trans + scoring) / b.collect_steps_per_s
        rows.append({"suite": s, "installed": "yes" if why is None else f"no ({why})", "train_tasks": len(tr),
                     "test_tasks": len(te), "train_episodes": b.train_episodes, "test_episodes": b.test_episodes,
                     "transitions": trans, "collect_min": c_s / 60})
        if why is None:
            suites.append(s)
            collect_s += c_s
    prompt = recipe.eval.prompt_size or recipe.train.model.context_len
    jobs = eval_jobs(recipe, suites, prompt)
    from ..tasks import get_task
    suite_of = {t.name: s for s in suites for sp in ("train", "test") for t in suite_tasks(s, recipe.suites[s], sp)}
    by_suite: dict[str, float] = defaultdict(float)
    for j in jobs:
        s = suite_of[j.task]
        by_suite[s] += j.episodes * (get_task(j.task).episode_length or 1000) / recipe.suites[s].eval_steps_per_s
    n_jobs = Counter(suite_of[j.task] for j in jobs)
    for r in rows:
        r["eval_jobs"] = n_jobs.get(r["suite"], 0)
        r["eval_min"] = by_suite.get(r["suite"], 0.0) / 60 / max(recipe.eval.workers, 1)
    eval_s = sum(by_suite.values()) / max(recipe.eval.workers, 1)
    tc = recipe.train
    train_s = tc.steps * recipe.expect.train_step_s
    out = {"recipe": recipe.name, "suites": rows, "groups": len(groups), "model_params": model_params(recipe, groups),
           "context_len": tc.model.context_len, "batch_size": tc.batch_size, "steps": tc.steps,
           "prompt_size": prompt, "retrieval_lambda": recipe.eval.retrieval_lambda,
           "budgets": {s: vars(recipe.suites[s]) for s in suites},
           "eval_jobs": len(jobs), "mix_jobs": sum(j.label == "mix" for j in jobs), "device": recipe.expect.device,
           "expected_s": {"collect": collect_s, "train": train_s, "evaluate": eval_s}}
    if recipe.expect.gpu_count:
        out["train_gpu_hours"] = train_s * recipe.expect.gpu_count / 3600
    return out


def print_plan(p: dict[str, Any]) -> None:
    from ..console import print_table
    from ..evaluation.report import suite_overrides
    sizes, mixes = suite_overrides(p["budgets"], "prompt_size"), suite_overrides(p["budgets"], "retrieval_lambda")
    print(f"recipe {p['recipe']!r}: what it would do (nothing is run)")
    print_table(p["suites"], ["suite", "installed", "train_tasks", "test_tasks", "train_episodes", "test_episodes",
                              "transitions", "collect_min", "eval_jobs", "eval_min"])
    print(f"model: {p['model_params']:,} parameters over {p['groups']} groups; context {p['context_len']}, "
          f"batch {p['batch_size']} per process, {p['steps']:,} steps; offline prompt {p['prompt_size']}"
          + (f", {sizes}" if sizes else "")
          + (f"; action mix λ {p['retrieval_lambda']:g}" + (f", {mixes}" if mixes else "")
             if p["retrieval_lambda"] or mixes else "")
          + f"; {p['eval_jobs']} evaluation jobs"
          + (f" ({p['mix_jobs']} of them the own prompt with the mix, the rest the model alone)"
             if p.get("mix_jobs") else ""))
    e = p["expected_s"]
    print(f"expected on {p['device']}: collect {e['collect'] / 60:.0f} min, train {e['train'] / 60:.0f} min, "
          f"evaluate {e['evaluate'] / 60:.0f} min; total {sum(e.values()) / 3600:.1f} h"
          + (f"; training {p['train_gpu_hours']:,.0f} GPU-hours" if "train_gpu_hours" in p else ""))
