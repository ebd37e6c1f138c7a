#!/usr/bin/env python
"""SinerGym: each task's random and demonstrator (RBC) returns beside the authors', and the fixed obs normalisation.

    OMP_NUM_THREADS=1 python scripts/score_tables/sinergym_scores.py [--tasks 'sinergym/*'] [--episodes 4] [--write]

Per task, ``--episodes`` episodes of each policy, reset with seeds seed, seed+1, ... (each episode is one month
drawn from the task's list by that seed): random = uniform actions in our [-1, 1] box, demonstrator = SinerGym's
RBC5Zone rule. The envs run with raw observations; the states both policies visit in the **train** tasks
(hot, cool) give each building's fixed observation mean/std. Our reward is SinerGym 3.5.1's default LinearReward,
not the authors' (their configuration files are not published), so the reference columns are for scale only.

``--write`` stores the scores in flowdpt/tasks/domains/data/sinergym/scores.json (after every task) and, once every
train task of a building has run, its normalisation in data/sinergym/obs_norm.json.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from flowdpt.tasks import policy_episodes, select_tasks
from flowdpt.tasks.domains import sinergym as sgd

DATA = Path(__file__).resolve().parents[2] / "flowdpt" / "tasks" / "domains"
STD_FLOOR = 1e-6  # a variable that never moves in the train tasks (e.g. none so far) is left unscaled


def run(task, policy: str, episodes: int, seed: int):
    """Returns, months, steps/s, the raw observations the policy saw and the env's observation variables."""
    env = sgd.make_env(task, seed, normalise=False)
    try:
        env.action_space.seed(seed)
        base = sgd.RBCDemonstrator(env) if policy == "demonstrator" else (lambda _o: env.action_space.sample())
        seen: list[np.ndarray] = []
        months: list[int] = []

        def act(obs):
            seen.append(np.asarray(obs, np.float64))
            return base(obs)

        t0 = time.perf_counter()
        eps = []
        for k in range(episodes):  # one at a time, to read each episode's month
            eps += policy_episodes(env, act, 1, seed + k)
            months.append(env.month)
        dt = time.perf_counter() - t0
        names = list(env.observation_variables)
    finally:
        env.close()
    steps = sum(e.steps for e in eps)
    return [e.ret for e in eps], months, steps / dt, np.stack(seen), names


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default="sinergym/*")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    scores_path, norm_path = DATA / sgd.SCORES_FILE, DATA / sgd.NORM_FILE
    scores = json.loads(scores_path.read_text()) if scores_path.exists() else {}
    norms = json.loads(norm_path.read_text()) if norm_path.exists() else {}
    tasks = select_tasks(args.tasks, domain=sgd.DOMAIN)
    pooled: dict[str, list[np.ndarray]] = {}
    variables: dict[str, list[str]] = {}
    print(f"{'task':30s} {'split':5s} {'months':>9s} {'random':>9s} {'rbc':>9s} {'ref_rnd':>8s} {'ref_exp':>8s} "
          f"{'steps/s':>8s}", flush=True)
    for task in tasks:
        t0 = time.perf_counter()
        rand, months_r, sps_r, obs_r, names = run(task, "random", args.episodes, args.seed)
        demo, months_d, sps_d, obs_d, _ = run(task, "demonstrator", args.episodes, args.seed)
        assert months_r == months_d  # same seeds, same months: the two policies face the same episodes
        ref = task.reference or {}
        b = task.params["building"]
        if task.split == "train":
            pooled.setdefault(b, []).extend([obs_r, obs_d])
        row = {"episodes": args.episodes, "seed": args.seed, "months": months_r,
               "random_score": float(np.mean(rand)), "random_score_std": float(np.std(rand)),
               "random_returns": [float(x) for x in rand],
               "demonstrator_score": float(np.mean(demo)), "demonstrator_score_std": float(np.std(demo)),
               "demonstrator_returns": [float(x) for x in demo], "demonstrator": "RBC5Zone",
               "reference_random_score": ref.get("random_score"), "reference_expert_score": ref.get("expert_score"),
               "steps_per_s": round(float((sps_r + sps_d) / 2), 1)}
        print(f"{task.short_name:30s} {task.split:5s} {','.join(map(str, months_r)):>9s} {row['random_score']:9.1f} "
              f"{row['demonstrator_score']:9.1f} {ref.get('random_score', float('nan')):8.0f} "
              f"{ref.get('expert_score', float('nan')):8.0f} {row['steps_per_s']:8.0f}  "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
        if args.write:
            scores[task.name] = row
            scores_path.parent.mkdir(parents=True, exist_ok=True)
            scores_path.write_text(json.dumps(scores, indent=1, sort_keys=True) + "\n")
        variables.setdefault(b, names)
    for b, chunks in pooled.items():
        trained = {t.name for t in tasks if t.params["building"] == b and t.split == "train"}
        every = {f"{sgd.DOMAIN}/{n}" for n in (f"{b}-{w}_{s}" for w, specs in sgd.TASK_MONTHS[b].items()
                                                if w != sgd.TEST_WEATHER for s in specs)}
        x = np.concatenate(chunks)
        mean, std = x.mean(0), x.std(0)
        std = np.where(std < STD_FLOOR, 1.0, std)
        print(f"{b}: normalisation from {len(x)} states of {len(trained)} train tasks")
        for v, m, s in zip(variables[b], mean, std):
            print(f"  {v:40s} mean {m:14.4f} std {s:14.4f}")
        if args.write and trained == every:
            norms[b] = {"variables": variables[b], "mean": mean.tolist(), "std": std.tolist(), "states": int(len(x)),
                        "tasks": sorted(trained), "policies": ["random", "RBC5Zone"],
                        "episodes_per_policy": args.episodes, "seed": args.seed}
            norm_path.parent.mkdir(parents=True, exist_ok=True)
            norm_path.write_text(json.dumps(norms, indent=1, sort_keys=True) + "\n")
        elif args.write:
            print(f"  (not written: only {len(trained)} of the {len(every)} train tasks ran)")


if __name__ == "__main__":
    main()
