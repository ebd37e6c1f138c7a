#!/usr/bin/env python
"""Kinetix table: for all 48 levels, the measured random and demonstrator returns beside the authors' random /
expert scores, the demonstrator's normalised score, and the status of the levels without one.

    python scripts/score_tables/kinetix_scores.py [--tasks 'kinetix/*'] [--episodes 30] \
        [--runs runs/kinetix-demonstrators] [--write] [--markdown docs/domains/kinetix_table.md]

Random = uniform actions in [-1, 1]^6. Demonstrator = the shipped actor (deterministic, and a level starts from
the same state every episode, so its episodes repeat). Normalised = (demonstrator - reference random) /
(reference expert - reference random); the acceptance bar is 0.8. ``--runs`` reads the training logs of
``scripts/train_kinetix_demonstrators.py`` for the status of unshipped levels. ``--write`` stores the scores in
flowdpt/tasks/domains/data/kinetix/scores.json, which fills the tasks' random_score / demonstrator_score.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from flowdpt.collection import score_rollouts
from flowdpt.tasks import select_tasks
from flowdpt.tasks.domains import kinetix as kx

OUT = Path(__file__).resolve().parents[2] / "flowdpt" / "tasks" / "domains" / kx.SCORES_FILE
BAR = 0.8


def status(task, runs: Path | None, score: float | None) -> str:
    log_path = runs / task.short_name / "train_log.json" if runs else None
    log = json.loads(log_path.read_text()) if log_path and log_path.exists() else None
    spent = f"{log['env_steps'] / 1e6:.2f}M steps" if log else ""  # wall times vary with the machine's load
    if score is not None:
        return ("shipped" if score >= BAR else "below 0.8") + (f" (trained {spent})" if log else "")
    if log is None:
        return "not trained"
    if "stopped" not in log:
        return f"interrupted at {spent} (rerun the training command to resume)"
    if log.get("stopped") == "solved":
        return f"solved in {spent}, not shipped"
    best = log.get("best", {}).get("return", float("nan"))
    return f"unsolved after {spent} (best return {best:+.0f}): needs a larger budget"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default="kinetix/*")
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--runs", type=Path, help="training directories of scripts/train_kinetix_demonstrators.py")
    ap.add_argument("--write", action="store_true")
    ap.add_argument("--markdown", type=Path, help="also write the table as Markdown to this file")
    args = ap.parse_args()
    old = json.loads(OUT.read_text()) if OUT.exists() else {}
    lines = ["| task | group | split | ref random | random | ref expert | demonstrator | normalised | status |",
             "|---|---|---|---|---|---|---|---|---|"]
    print(f"{'task':34s} {'split':5s} " + " ".join(f"{h:>7s}" for h in ("ref_rnd", "random", "ref_exp", "demo", "norm"))
          + "  status")
    for task in select_tasks(args.tasks, domain=kx.DOMAIN):
        t0 = time.perf_counter()
        ref = task.reference or {}
        rand, _ = score_rollouts(task, "random", args.episodes, np.random.SeedSequence([args.seed, 1]))
        row = {"episodes": args.episodes, "random_score": float(np.mean(rand)), "random_score_std": float(np.std(rand)),
               "reference_random_score": ref.get("random_score"), "reference_expert_score": ref.get("expert_score")}
        demo = norm = None
        if kx.has_demonstrator(task.short_name):
            d, ok = score_rollouts(task, "demonstrator", args.episodes, np.random.SeedSequence([args.seed, 2]))
            demo = float(np.mean(d))
            norm = (demo - ref["random_score"]) / (ref["expert_score"] - ref["random_score"])
            row.update(demonstrator_score=demo, demonstrator_success_rate=float(np.mean(ok)), normalised=norm)
        st = status(task, args.runs, norm)
        fmt = lambda x: "-" if x is None else f"{x:+.2f}"  # noqa: E731
        cells = [fmt(ref.get("random_score")), fmt(row["random_score"]), fmt(ref.get("expert_score")), fmt(demo),
                 fmt(norm)]
        print(f"{task.short_name:34s} {task.split:5s} " + " ".join(f"{c:>7s}" for c in cells)
              + f"  {st}  ({time.perf_counter() - t0:.0f} s)", flush=True)
        lines.append(f"| {task.short_name} | {task.group} | {task.split} | " + " | ".join(cells) + f" | {st} |")
        if args.write:
            old[task.name] = row
            OUT.parent.mkdir(parents=True, exist_ok=True)
            OUT.write_text(json.dumps(old, indent=1, sort_keys=True) + "\n")  # after every level
    if args.markdown:
        args.markdown.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
