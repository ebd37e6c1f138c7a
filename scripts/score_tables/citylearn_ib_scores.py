#!/usr/bin/env python
"""Acceptance tables for issue 5: demonstrator vs random vs the authors' scores, per task.

    OMP_NUM_THREADS=1 nice -n 19 python scripts/score_tables/citylearn_ib_scores.py --domain all --write-scores

CityLearn: the LP demonstrator's return must reach the reference expert_score on >= 80 % of the 24 tasks
and beat random on all. Industrial Benchmark: the shipped PPO demonstrator must stay within 5 % of the
reference expert_score on every setpoint (scores are negative: return >= 1.05 * expert), over 10 episodes.
``--write-scores`` stores the measured random/demonstrator scores as package data (``data/*/scores.json``),
which fills the tasks' random_score / demonstrator_score fields.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from flowdpt.tasks import get_task, policy_episodes, select_tasks

DATA = Path(__file__).resolve().parents[2] / "flowdpt" / "tasks" / "domains" / "data"


def rollout(env, policy, seed: int) -> tuple[float, int]:
    (ep,) = policy_episodes(env, policy, 1, seed)
    return ep.ret, ep.steps


def random_policy(env, seed: int):
    rng = np.random.default_rng(seed)
    lo, hi = env.action_space.low, env.action_space.high
    return lambda obs: rng.uniform(lo, hi).astype(np.float32)


def table(rows: list[dict], cols: list[tuple[str, str, str]]) -> str:
    head = " | ".join(h for h, _, _ in cols)
    lines = [f"| {head} |", "|" + "|".join("---" for _ in cols) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(format(r[k], f) if f else str(r[k]) for _, k, f in cols) + " |")
    return "\n".join(lines)


def citylearn_table(random_episodes: int, seed: int, pattern: str = "citylearn/*",
                    partial: Path | None = None) -> tuple[list[dict], dict]:
    rows = []
    for task in select_tasks(pattern):
        env = task.make_env(seed)
        rand = [rollout(env, random_policy(env, seed + k), seed + k)[0] for k in range(random_episodes)]
        # --random-episodes 0 (a quick LP-only pass): compare with the reference random score instead
        zero = rollout(env, lambda o: np.zeros(env.action_space.shape, np.float32), seed)[0] if rand else float("nan")
        rand_mean = float(np.mean(rand)) if rand else float(task.reference["random_score"])
        demo = task.make_demonstrator(env)
        c0 = time.process_time()
        dret, n = rollout(env, demo, seed)  # the simulation and the LP are deterministic: one episode
        dt = time.process_time() - c0  # CPU time: wall time means little on a shared machine
        ref = task.reference
        rows.append({"task": task.short_name, "split": task.split, "ref_random": ref["random_score"],
                     "ref_expert": ref["expert_score"], "random": float(np.mean(rand)) if rand else float("nan"),
                     "random_std": float(np.std(rand)) if rand else float("nan"), "zero": zero, "demo": dret,
                     "demo_vs_ref": dret - ref["expert_score"], "ok_expert": dret >= ref["expert_score"],
                     "ok_random": dret > rand_mean, "ms_per_step": 1000 * dt / n,
                     "lp_ms_per_solve": 1000 * demo.cpu_seconds / max(demo.solves, 1), "episodes": random_episodes})
        if partial:
            partial.write_text(json.dumps(rows, indent=1, default=float))
        print(f"  {task.short_name}: demo {dret:.1f} (ref {ref['expert_score']:.1f}), random {rand_mean:.1f}, "
              f"CPU {1000 * dt / n:.1f} ms/step (LP {1000 * demo.cpu_seconds / max(demo.solves, 1):.1f} ms/solve)", flush=True)
    summary = {"tasks": len(rows), "demo_ge_ref_expert": sum(r["ok_expert"] for r in rows),
               "demo_gt_random": sum(r["ok_random"] for r in rows)}
    summary["pass"] = (summary["demo_ge_ref_expert"] >= 0.8 * len(rows)) and summary["demo_gt_random"] == len(rows)
    return rows, summary


def ib_table(episodes: int, seed: int) -> tuple[list[dict], dict]:
    rows = []
    for task in sorted(select_tasks("industrial_benchmark/*"), key=lambda t: t.params["setpoint"]):
        env = task.make_env(seed)
        rand = [rollout(env, random_policy(env, seed + k), seed + k)[0] for k in range(episodes)]
        demo = task.make_demonstrator(env)
        dem = [rollout(env, demo, seed + 1000 + k)[0] for k in range(episodes)]
        ref = task.reference
        d = float(np.mean(dem))
        rows.append({"task": task.short_name, "setpoint": task.params["setpoint"], "split": task.split,
                     "ref_random": ref["random_score"], "ref_expert": ref["expert_score"],
                     "random": float(np.mean(rand)), "random_std": float(np.std(rand)), "demo": d,
                     "demo_std": float(np.std(dem)), "pct_of_ref": 100.0 * ref["expert_score"] / d,
                     "ok": d >= 1.05 * ref["expert_score"], "episodes": episodes})
    summary = {"tasks": len(rows), "within_5pct": sum(r["ok"] for r in rows)}
    summary["pass"] = summary["within_5pct"] == len(rows)
    return rows, summary


def write_scores(path: Path, rows: list[dict], demo_std_key: str | None) -> None:
    out = {}
    for r in rows:
        out[r["task"]] = {"random_score": r["random"], "random_score_std": r["random_std"],
                          "demonstrator_score": r["demo"], "episodes": r["episodes"],
                          "reference_random_score": r["ref_random"], "reference_expert_score": r["ref_expert"]}
        if demo_std_key:
            out[r["task"]]["demonstrator_score_std"] = r[demo_std_key]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {path}")


def fill_random(path: Path, pattern: str, episodes: int, seed: int) -> None:
    """Measure the random score of every task in ``path`` (matching ``pattern``) that has none yet, in place."""
    scores = json.loads(path.read_text())
    for task in select_tasks(pattern):
        row = scores.get(task.short_name)
        if row is None or row.get("random_score") is not None:
            continue
        env = task.make_env(seed)
        t0 = time.perf_counter()
        rand = [rollout(env, random_policy(env, seed + k), seed + k)[0] for k in range(episodes)]
        row.update(random_score=float(np.mean(rand)), random_score_std=float(np.std(rand)), random_episodes=episodes)
        path.write_text(json.dumps(scores, indent=1) + "\n")  # after every task: nothing lost on a crash
        print(f"  {task.short_name}: random {row['random_score']:.1f} (ref {row['reference_random_score']:.1f}), "
              f"demo {row['demonstrator_score']:.1f}, {time.perf_counter() - t0:.0f} s", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--domain", choices=["citylearn", "ib", "all"], default="all")
    ap.add_argument("--episodes", type=int, default=10, help="IB episodes per policy and setpoint")
    ap.add_argument("--random-episodes", type=int, default=5, help="CityLearn random-policy episodes per task")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--write-scores", action="store_true")
    ap.add_argument("--json", type=Path, default=None, help="also dump the rows here (CityLearn: after each task)")
    ap.add_argument("--tasks", default="citylearn/*", help="CityLearn task pattern (default: all 24)")
    ap.add_argument("--fill-random", action="store_true",
                    help="CityLearn: only measure the missing random scores in the shipped scores.json")
    args = ap.parse_args()
    try:
        import torch
        torch.set_num_threads(1)
    except ImportError:
        pass
    get_task("citylearn/2022_phase_1_task_00")  # load the registry
    dump = {}
    if args.fill_random:
        fill_random(DATA / "citylearn" / "scores.json", args.tasks, max(args.random_episodes, 1), args.seed)
        return
    if args.domain in ("citylearn", "all"):
        t0 = time.perf_counter()
        rows, summ = citylearn_table(args.random_episodes, args.seed, args.tasks,
                                     args.json.with_suffix(".citylearn.partial.json") if args.json else None)
        print(f"\nCityLearn ({time.perf_counter() - t0:.0f} s wall): LP demonstrator (1 episode; deterministic), "
              f"random ({args.random_episodes} episodes), zero action, reference")
        print(table(rows, [("task", "task", ""), ("split", "split", ""), ("ref random", "ref_random", ".1f"),
                           ("ref expert", "ref_expert", ".1f"), ("random", "random", ".1f"), ("zero", "zero", ".1f"),
                           ("LP demo", "demo", ".1f"), ("demo - ref expert", "demo_vs_ref", "+.1f"),
                           ("≥ ref expert", "ok_expert", ""), ("> random", "ok_random", ""),
                           ("CPU ms/step env+LP", "ms_per_step", ".1f"), ("CPU ms/LP solve", "lp_ms_per_solve", ".1f")]))
        print(json.dumps(summ))
        dump["citylearn"] = {"rows": rows, "summary": summ}
        if args.write_scores:
            write_scores(DATA / "citylearn" / "scores.json", rows, None)
    if args.domain in ("ib", "all"):
        t0 = time.perf_counter()
        rows, summ = ib_table(args.episodes, args.seed)
        print(f"\nIndustrial Benchmark ({time.perf_counter() - t0:.0f} s): PPO demonstrator and random, "
              f"{args.episodes} episodes each")
        print(table(rows, [("task", "task", ""), ("split", "split", ""), ("ref random", "ref_random", ".1f"),
                           ("ref expert", "ref_expert", ".1f"), ("random", "random", ".1f"), ("PPO demo", "demo", ".1f"),
                           ("± std", "demo_std", ".1f"), ("ref/demo %", "pct_of_ref", ".1f"),
                           ("within 5 %", "ok", "")]))
        print(json.dumps(summ))
        dump["industrial_benchmark"] = {"rows": rows, "summary": summ}
        if args.write_scores:
            write_scores(DATA / "ib" / "scores.json", rows, "demo_std")
    if args.json:
        args.json.write_text(json.dumps(dump, indent=1, default=float))


if __name__ == "__main__":
    main()
