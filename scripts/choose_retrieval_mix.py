#!/usr/bin/env python
"""Choose each suite's action mix (``suites.<s>.retrieval_lambda``) on its training tasks.

REGENT's mix (``Agent(retrieval_lambda=...)``) helps where the demonstrator prompt's nearest state tells the
action (a deterministic task, a prompt that replays it) and hurts where it does not (a hidden state, noisy
dynamics). This runs the recipe's own-prompt offline jobs of every suite's *training* tasks once per candidate
lambda, on a reproduction's data and checkpoint, and prints per suite the mean normalised score of each (tasks
weighted equally) and its choice. Held-out tasks are never run, so the choice does not see them. A candidate
replaces the recipe's ``eval.retrieval_lambda`` for a suite only where its mean is more than ``--tie`` above the
recipe's and the gain is not one task's noise: task by task it is either above beyond chance (paired t > 2) or
nowhere below by more than ``--tie`` (a few episodes of a task that ends in a crash or an arrival swing 0.3).
Of the candidates that pass, the best mean wins.

    python scripts/choose_retrieval_mix.py --recipe cpu-kinetix --out runs/cpu --lambdas 0,0.1,1,10

Results go to ``<out>/eval-mix`` (resumable: a rerun skips the jobs that have a file) and ``choice.json`` there.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from flowdpt.evaluation.jobs import load_records, run_jobs
from flowdpt.evaluation.scores import beats, task_means
from flowdpt.experiments.recipe import Recipe
from flowdpt.experiments.reproduce import Reproduction, eval_jobs
from flowdpt.tasks import get_task
from flowdpt.training.checkpoint import resolve_checkpoint


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recipe", required=True, help="shipped recipe name or YAML path")
    ap.add_argument("--out", type=Path, required=True, help="the reproduction's directory (data/, train/)")
    ap.add_argument("--lambdas", default="0,0.1,1,10", help="comma-separated candidates; 0: the model alone")
    ap.add_argument("--suites", default="", help="comma-separated suites (default: the recipe's installed ones)")
    ap.add_argument("--tie", type=float, default=0.02, help="margin a candidate must beat the recipe's by")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    recipe = Recipe.load(a.recipe)
    rep = Reproduction(recipe, a.out, progress=False)
    suites = [s for s in a.suites.split(",") if s] or rep.suites
    lambdas = sorted({float(x) for x in a.lambdas.split(",")} | {recipe.eval.retrieval_lambda})
    own = {s: [j for j in eval_jobs(recipe, [s], rep.prompt_size)
               if j.label == "own" and get_task(j.task).split == "train"] for s in suites}
    jobs = {(s, lam): [replace(j, retrieval_lambda=lam) for j in own[s]] for s in suites for lam in lambdas}
    out = a.out / "eval-mix"
    e = recipe.eval
    run_jobs(resolve_checkpoint(rep.run_dir), [j for js in jobs.values() for j in js], out, workers=a.workers,
             data=rep.data, device=e.device, seed0=e.seed, progress=True, batch_tasks=e.batch_tasks,
             prompt_select=e.prompt_select)
    per_task = {(s, lam): task_means(load_records(out, jobs[s, lam])) for s in suites for lam in lambdas}
    score = {s: {lam: float(np.mean(list(per_task[s, lam].values()))) for lam in lambdas} for s in suites}
    base = recipe.eval.retrieval_lambda
    choice = {}
    print(f"own-prompt offline score of training tasks (mean over tasks); recipe lambda {base:g}")
    print("suite".ljust(22) + "".join(f"λ={lam:g}".rjust(9) for lam in lambdas) + "   choice")
    for s in suites:
        passing = [lam for lam in lambdas if lam != base and beats(per_task[s, lam], per_task[s, base], a.tie)]
        choice[s] = max(passing, key=lambda lam: score[s][lam]) if passing else None
        print(s.ljust(22) + "".join(f"{score[s][lam]:9.2f}" for lam in lambdas)
              + f"   {'recipe' if choice[s] is None else f'{choice[s]:g}'}")
    picks = {s: lam for s, lam in choice.items() if lam is not None}
    if picks:
        print("\nfor the recipe's suites section:")
        for s, lam in picks.items():
            print(f"  {s}: {{retrieval_lambda: {lam:g}}}")
    (out / "choice.json").write_text(json.dumps({"recipe": recipe.name, "lambdas": lambdas, "tie": a.tie,
                                                 "score": {s: {f"{k:g}": v for k, v in d.items()}
                                                           for s, d in score.items()},
                                                 "choice": choice}, indent=1))


if __name__ == "__main__":
    main()
