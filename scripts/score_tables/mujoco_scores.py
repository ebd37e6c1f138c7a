#!/usr/bin/env python
"""MuJoCo acceptance table: each task's random and demonstrator returns beside the authors' scores.

    OMP_NUM_THREADS=1 python scripts/score_tables/mujoco_scores.py [--tasks 'mujoco/*'] [--episodes 10] [--write]

Random = uniform actions in the action box; demonstrator = the shipped actor (``data/mujoco/<Env>-v4.npz``),
deterministic. ``norm`` = (demonstrator - reference random) / (reference expert - reference random), the issue's
bar being >= 0.8 on InvertedPendulum, InvertedDoublePendulum, Reacher, Swimmer, Hopper and HalfCheetah.
``--write`` stores the measured scores in flowdpt/tasks/domains/data/mujoco/scores.json (they fill the tasks'
random_score / demonstrator_score).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from flowdpt.collection import score_rollouts
from flowdpt.errors import FlowDPTError
from flowdpt.tasks import get_task, select_tasks
from flowdpt.tasks.domains import mujoco as mjd

REQUIRED = ("InvertedPendulum", "InvertedDoublePendulum", "Reacher", "Swimmer", "Hopper", "HalfCheetah")
OUT = Path(__file__).resolve().parents[2] / "flowdpt" / "tasks" / "domains" / mjd.SCORES_FILE


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default="mujoco/*")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    scores = json.loads(OUT.read_text()) if OUT.exists() else {}
    rows = []
    print(f"{'task':42s} {'split':5s} {'random':>10s} {'demo':>10s} {'ref_rnd':>9s} {'ref_exp':>9s} {'norm':>6s}  status")
    for task in select_tasks(args.tasks):
        env_id = task.params["env_id"]
        if env_id in mjd.NOT_RUNNABLE:
            print(f"{task.short_name:42s} {task.split:5s} {'':>10s} {'':>10s}  not runnable: {mjd.NOT_RUNNABLE[env_id]}")
            continue
        ss = np.random.SeedSequence([args.seed, 1])
        t0 = time.perf_counter()
        rand = score_rollouts(task, "random", args.episodes, ss)[0]
        try:
            demo = score_rollouts(task, "demonstrator", args.episodes, np.random.SeedSequence([args.seed, 2]))[0]
            status = "ok"
        except FlowDPTError:
            demo, status = None, "no demonstrator shipped"
        ref = get_task(env_id).reference or {}
        norm = None
        if demo is not None and ref.get("expert_score") is not None:
            norm = (np.mean(demo) - ref["random_score"]) / (ref["expert_score"] - ref["random_score"])
            if env_id.split("-v")[0] in REQUIRED and task.split == "train":
                status = "PASS" if norm >= 0.8 else "below 0.8"
        row = {"task": task.name, "split": task.split, "random_score": float(np.mean(rand)),
               "random_score_std": float(np.std(rand)), "episodes": args.episodes,
               "reference_random_score": ref.get("random_score"), "reference_expert_score": ref.get("expert_score")}
        if demo is not None:
            row.update(demonstrator_score=float(np.mean(demo)), demonstrator_score_std=float(np.std(demo)),
                       normalized_vs_reference=None if norm is None else float(norm))
        rows.append(row)
        fmt = lambda v, f: format(v, f) if v is not None else "-"  # noqa: E731
        print(f"{task.short_name:42s} {task.split:5s} {np.mean(rand):10.1f} {fmt(row.get('demonstrator_score'), '10.1f'):>10s} "
              f"{fmt(ref.get('random_score'), '9.1f'):>9s} {fmt(ref.get('expert_score'), '9.1f'):>9s} "
              f"{fmt(norm, '6.2f'):>6s}  {status}  ({time.perf_counter() - t0:.0f} s)", flush=True)
        if args.write:
            scores[task.name] = {k: v for k, v in row.items() if k not in ("task", "split")}
            OUT.parent.mkdir(parents=True, exist_ok=True)
            OUT.write_text(json.dumps(scores, indent=1, sort_keys=True) + "\n")  # after every task
    req = [r for r in rows if r["split"] == "train" and r["task"].endswith("-v4")
           and r["task"].split("/")[1].split("-v")[0] in REQUIRED]
    ok = [r for r in req if (r.get("normalized_vs_reference") or -1) >= 0.8]
    print(f"required demonstrators >= 0.8 of the reference (normalised): {len(ok)} / {len(REQUIRED)}")


if __name__ == "__main__":
    main()
