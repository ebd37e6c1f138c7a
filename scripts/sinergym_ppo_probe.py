#!/usr/bin/env python
"""Does a short PPO run beat the RBC demonstrator on one SinerGym task? (decides whether to train PPO experts)

    OMP_NUM_THREADS=1 python scripts/sinergym_ppo_probe.py [--task sinergym/5zone-hot_sep] [--steps 40000]

Trains Stable-Baselines3 PPO (default hyper-parameters, MlpPolicy) on our env (fixed normalisation, [-1, 1]
actions) for ``--steps`` steps, then runs ``--eval`` deterministic episodes of PPO, the RBC and random actions
with the same reset seeds (so the same months and weather noise), and prints the returns and the time spent.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from flowdpt.tasks import get_task, policy_episodes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="sinergym/5zone-hot_sep")
    ap.add_argument("--steps", type=int, default=40_000)
    ap.add_argument("--eval", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    from stable_baselines3 import PPO
    import torch
    torch.set_num_threads(1)
    task = get_task(args.task)
    env = task.make_env(args.seed)
    t0 = time.perf_counter()
    model = PPO("MlpPolicy", env, seed=args.seed, verbose=0, device="cpu")
    model.learn(total_timesteps=args.steps)
    train_s = time.perf_counter() - t0
    seeds = 10_000 + args.seed
    ppo = policy_episodes(env, lambda o: model.predict(o, deterministic=True)[0], args.eval, seeds)
    rbc = policy_episodes(env, task.make_demonstrator(env), args.eval, seeds)
    env.action_space.seed(args.seed)
    rnd = policy_episodes(env, lambda o: env.action_space.sample(), args.eval, seeds)
    env.close()
    print(f"task {task.name}: PPO {args.steps} steps in {train_s:.0f} s ({args.steps / train_s:.0f} steps/s)")
    for name, eps in (("PPO", ppo), ("RBC", rbc), ("random", rnd)):
        print(f"  {name:7s} return {np.mean([e.ret for e in eps]):9.1f}  ({', '.join(f'{e.ret:.1f}' for e in eps)})")
    ref = task.reference or {}
    print(f"  reference: random {ref.get('random_score')}, expert {ref.get('expert_score')}")


if __name__ == "__main__":
    main()
