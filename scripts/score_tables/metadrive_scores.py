#!/usr/bin/env python
"""MetaDrive acceptance table: random and demonstrator returns per task, the demonstrator's arrive_dest rate, and
the authors' random / expert scores beside them.

    OMP_NUM_THREADS=1 python scripts/score_tables/metadrive_scores.py [--tasks 'metadrive/*'] [--episodes 10] \
        [--write]
    OMP_NUM_THREADS=1 python scripts/score_tables/metadrive_scores.py --demonstrator idm   # try the other policy

Random = uniform actions in [-1, 1]^2; demonstrator = the task's ``params["demonstrator"]`` (PPO ``expert`` or
``idm``) unless --demonstrator names one. The acceptance: the demonstrator arrives in >= 90 % of the episodes on
every training map. ``--write`` (only with the tasks' own demonstrators) stores the scores in
flowdpt/tasks/domains/data/metadrive/scores.json, which fills the tasks' random_score / demonstrator_score.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from flowdpt.collection import score_rollouts
from flowdpt.errors import FlowDPTError
from flowdpt.tasks import select_tasks
from flowdpt.tasks.domains import metadrive as mdd

OUT = Path(__file__).resolve().parents[2] / "flowdpt" / "tasks" / "domains" / mdd.SCORES_FILE
BAR = 0.9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default="metadrive/*")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--demonstrator", choices=("task",) + mdd.DEMONSTRATORS, default="task")
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    if args.write and args.demonstrator != "task":
        raise FlowDPTError("--write stores the tasks' own demonstrators' scores: drop --demonstrator")
    rows = []
    print(f"{'task':12s} {'split':5s} {'demo':6s} {'random':>7s} {'demo_ret':>8s} {'arrive':>6s} {'ref_rnd':>7s} "
          f"{'ref_exp':>7s}  status")
    for task in select_tasks(args.tasks):
        kind = task.params["demonstrator"] if args.demonstrator == "task" else args.demonstrator
        task_run = task.replace(params={**task.params, "demonstrator": kind})
        t0 = time.perf_counter()
        rand, rand_ok = score_rollouts(task_run, "random", args.episodes, np.random.SeedSequence([args.seed, 1]))
        demo, demo_ok = score_rollouts(task_run, "demonstrator", args.episodes, np.random.SeedSequence([args.seed, 2]))
        arrive = float(np.mean(demo_ok))
        ref = task.reference or {}
        status = ("PASS" if arrive >= BAR else "FAIL") if task.split == "train" else "(test)"
        row = {"task": task.name, "split": task.split, "demonstrator": kind, "episodes": args.episodes,
               "random_score": float(np.mean(rand)), "random_score_std": float(np.std(rand)),
               "random_arrive_rate": float(np.mean(rand_ok)),
               "demonstrator_score": float(np.mean(demo)), "demonstrator_score_std": float(np.std(demo)),
               "demonstrator_arrive_rate": arrive,
               "reference_random_score": ref.get("random_score"), "reference_expert_score": ref.get("expert_score")}
        rows.append(row)
        nan = float("nan")
        print(f"{task.short_name:12s} {task.split:5s} {kind:6s} {row['random_score']:7.1f} "
              f"{row['demonstrator_score']:8.1f} {arrive:6.0%} {ref.get('random_score', nan):7.1f} "
              f"{ref.get('expert_score', nan):7.1f}  {status}  ({time.perf_counter() - t0:.0f} s)", flush=True)
        if args.write:
            scores = json.loads(OUT.read_text()) if OUT.exists() else {}  # re-read: runs may share the file
            scores[task.name] = {k: v for k, v in row.items() if k not in ("task", "split")}
            OUT.parent.mkdir(parents=True, exist_ok=True)
            OUT.write_text(json.dumps(scores, indent=1, sort_keys=True) + "\n")  # after every task
    train = [r for r in rows if r["split"] == "train"]
    ok = [r for r in train if r["demonstrator_arrive_rate"] >= BAR]
    print(f"training maps where the demonstrator arrives in >= {BAR:.0%} of {args.episodes} episodes: "
          f"{len(ok)} / {len(train)}")


if __name__ == "__main__":
    main()
