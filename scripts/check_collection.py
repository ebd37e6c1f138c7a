#!/usr/bin/env python
"""Collect CND histories for issue-5 tasks, validate every file, print first- vs last-tenth returns.

    OMP_NUM_THREADS=1 nice -n 19 python scripts/check_collection.py \
        --tasks 'industrial_benchmark/*' --episodes 30 --score-episodes 5 --out /tmp/ib_data
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from flowdpt.collection.collect import CollectConfig, collect, task_dir
from flowdpt.data.format import episode_starts, history_files, read_history
from flowdpt.tasks import get_task


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--score-episodes", type=int, default=5)
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args()
    try:
        import torch
        torch.set_num_threads(1)
    except ImportError:
        pass
    t0, c0 = time.perf_counter(), time.process_time()
    rows = collect(args.tasks, args.out, CollectConfig(episodes=args.episodes, score_episodes=args.score_episodes,
                                                        workers=args.workers), progress=False)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0  # cpu: this process only (workers=1)
    print("| task | transitions | first tenth | last tenth | rising | random | demonstrator | steps/s | files ok |")
    print("|---|---|---|---|---|---|---|---|---|")
    ok_all = True
    for r in rows:
        task = get_task(r["task"])
        files = history_files(task_dir(args.out, task))
        ok = True
        for f in files:
            h = read_history(f)  # raises DatasetError on a malformed history
            starts = episode_starts(h["step_num"])
            ok &= len(starts) == args.episodes and h["observation"].shape[1] == task.obs_dim
            ok &= bool(np.all(np.isfinite(h["demonstrator_action"])))
        rising = r["last_tenth"] > r["first_tenth"]
        ok_all &= ok and rising
        print(f"| {task.short_name} | {r['transitions']} | {r['first_tenth']:.1f} | {r['last_tenth']:.1f} | {rising} | "
              f"{r['random_score']:.1f} | {r['demonstrator_score']:.1f} | {r['steps_per_second']:.0f} | {ok} |")
    print(json.dumps({"tasks": len(rows), "all_rising_and_valid": ok_all, "wall_seconds": round(wall, 1), "cpu_seconds": round(cpu, 1),
                      "episodes": args.episodes, "score_episodes": args.score_episodes}))


if __name__ == "__main__":
    main()
