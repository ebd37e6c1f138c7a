"""``demonstrators train``: the trained demonstrators (Stable-Baselines3; PPO in JAX for Kinetix levels)."""
from __future__ import annotations

import argparse

from ..errors import FlowDPTError


def add(sub: argparse._SubParsersAction) -> None:
    dm = sub.add_parser("demonstrators", help="trained demonstrators").add_subparsers(dest="sub", required=True)
    dt = dm.add_parser("train", help="train a demonstrator and export its actor")
    dt.add_argument("--env", required=True, help="a Gymnasium id with a recipe (Hopper-v4) or a Kinetix task")
    dt.add_argument("--steps", type=int, help="environment steps (default: the env's recipe)")
    dt.add_argument("--algo", choices=["sac", "td3", "ppo"], help="default: the env's recipe")
    dt.add_argument("--seed", type=int, default=0)
    dt.add_argument("--out", help="default: runs/demonstrators/<env>")
    dt.add_argument("--eval-every", type=int, help="env steps between evaluations (default 10000; Kinetix: 5 updates)")
    dt.add_argument("--eval-episodes", type=int, default=5)
    dt.add_argument("--resume", action="store_true", help="continue from the saved model in --out")
    dt.set_defaults(fn=cmd_demonstrators_train)


def cmd_demonstrators_train(a: argparse.Namespace) -> int:
    if a.env.startswith("kinetix/"):
        from ..demonstrators.ppo_jax import PPOConfig, train_kinetix_demonstrator
        if a.algo not in (None, "ppo"):
            raise FlowDPTError(f"Kinetix demonstrators are trained with PPO in JAX, not {a.algo!r}")
        cfg = PPOConfig(seed=a.seed)
        cfg.steps = a.steps or cfg.steps
        cfg.eval_every = max(1, round(a.eval_every / cfg.batch)) if a.eval_every else cfg.eval_every
        path = train_kinetix_demonstrator(a.env, a.out or f"runs/demonstrators/{a.env}", cfg=cfg, resume=a.resume)
    else:
        from ..demonstrators.train import train_demonstrator
        path = train_demonstrator(a.env, a.out or f"runs/demonstrators/{a.env}", steps=a.steps, seed=a.seed,
                                  algo=a.algo, eval_every=a.eval_every or 10_000, eval_episodes=a.eval_episodes,
                                  resume=a.resume)
    print(f"best actor: {path} (log: {path.parent / 'train_log.json'})")
    return 0
