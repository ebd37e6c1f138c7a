#!/usr/bin/env python
"""Train the Industrial Benchmark demonstrator: one setpoint-conditioned PPO policy (Stable-Baselines3)
over all 21 setpoints, then export its MLP to ``flowdpt/tasks/domains/data/ib/ppo_policy.npz``.

The policy reads privileged simulator state (``policy_features``: hidden fatigue, goldstone state, the
operational-cost buffer), which a DPT demonstrator may do. Retrain the shipped weights with:

    OMP_NUM_THREADS=1 nice -n 19 python scripts/train_ib_demonstrator.py --steps 1000000 --seed 0

Needs: industrial-benchmark-python, scipy, stable-baselines3 (``pip install 'flowdpt[ib,train]'``).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

from flowdpt.tasks.domains._ib_env import POLICY_FEATURES, IndustrialBenchmarkEnv, policy_features
from flowdpt.tasks.domains._ib_policy import MLPPolicy

SETPOINTS = list(range(0, 101, 5))
REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "flowdpt" / "tasks" / "domains" / "data" / "ib"


class MultiSetpointEnv(gym.Env):
    """A fresh setpoint, drawn uniformly from SETPOINTS, at every reset; observation = policy_features."""

    def __init__(self, seed: int, setpoints=SETPOINTS):
        self.rng = np.random.default_rng(seed)
        self.envs = {p: IndustrialBenchmarkEnv(p, seed=int(self.rng.integers(2**31))) for p in setpoints}
        self.setpoints = list(setpoints)
        self.cur = self.envs[self.setpoints[0]]
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (POLICY_FEATURES,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.cur = self.envs[self.setpoints[int(self.rng.integers(len(self.setpoints)))]]
        self.cur.reset()
        return policy_features(self.cur.ids), {}

    def step(self, action):
        _, r, term, trunc, info = self.cur.step(action)
        return policy_features(self.cur.ids), r, term, trunc, info


def export(model, path: Path, extra: dict) -> None:
    """Write the deterministic actor (mlp_extractor.policy_net + action_net) as plain arrays."""
    pol = model.policy
    linears = [m for m in pol.mlp_extractor.policy_net if hasattr(m, "weight")] + [pol.action_net]
    arrays = {"n_layers": np.array(len(linears)), "features_version": np.array(1)}
    for i, m in enumerate(linears):
        arrays[f"w{i}"] = m.weight.detach().cpu().numpy().astype(np.float32)
        arrays[f"b{i}"] = m.bias.detach().cpu().numpy().astype(np.float32)
    for k, v in extra.items():
        arrays[k] = np.asarray(v)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".partial.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)


def evaluate(policy: MLPPolicy, episodes: int, seed: int, setpoints=SETPOINTS) -> dict[int, float]:
    out = {}
    for p in setpoints:
        env = IndustrialBenchmarkEnv(p, seed=seed + p)
        rets = []
        for _ in range(episodes):
            env.reset()
            total, done = 0.0, False
            while not done:
                _, r, term, trunc, _ = env.step(policy(policy_features(env.ids)))
                total += r
                done = term or trunc
            rets.append(total)
        out[p] = float(np.mean(rets))
    return out


def reference_experts() -> dict[int, float]:
    from flowdpt.tasks import get_task
    return {p: get_task(f"industrial_benchmark/industrial-benchmark-{p}-v1").reference["expert_score"]
            for p in SETPOINTS}


def worst_ratio(scores: dict[int, float], ref: dict[int, float]) -> float:
    """min over setpoints of ref/score (>= 1/1.05 means within 5 % of the reference; scores are negative)."""
    return min(ref[p] / scores[p] for p in scores)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=1_000_000, help="PPO environment steps (the budget)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-envs", type=int, default=8)
    ap.add_argument("--eval-every", type=int, default=250_000)
    ap.add_argument("--eval-episodes", type=int, default=5)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--save-sb3", type=Path, default=None, help="also save the SB3 model zip here")
    args = ap.parse_args()

    import torch
    torch.set_num_threads(1)
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = DummyVecEnv([lambda i=i: MultiSetpointEnv(args.seed * 1000 + i) for i in range(args.n_envs)])
    venv = VecNormalize(venv, norm_obs=False, norm_reward=True, gamma=0.98)
    model = PPO("MlpPolicy", venv, n_steps=1024, batch_size=512, n_epochs=10, learning_rate=3e-4,
                gamma=0.98, gae_lambda=0.95, clip_range=0.2, ent_coef=0.0, max_grad_norm=0.5,
                policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[128, 128]), log_std_init=-0.5),
                seed=args.seed, device="cpu", verbose=0)
    ref = reference_experts()
    policy_path = args.out / "ppo_policy.npz"
    best = {"ratio": -np.inf}
    log: list[dict] = []
    t0 = time.time()

    class Evaluator(BaseCallback):
        def __init__(self):
            super().__init__()
            self.next_eval = args.eval_every

        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:
            # evaluate between PPO iterations only, so that a run with a smaller --steps reproduces the
            # evaluations (and the exported weights) of a longer run up to that point
            if self.num_timesteps >= self.next_eval:
                while self.next_eval <= self.num_timesteps:
                    self.next_eval += args.eval_every
                self._eval()

        def _eval(self):
            tmp = args.out / "candidate.partial.npz"
            export(self.model, tmp, {})
            scores = evaluate(MLPPolicy.load(tmp), args.eval_episodes, seed=10_000)
            tmp.unlink()
            ratio = worst_ratio(scores, ref)
            row = {"steps": self.num_timesteps, "minutes": (time.time() - t0) / 60, "worst_ratio": ratio,
                   "mean_ratio": float(np.mean([ref[p] / scores[p] for p in scores])),
                   "scores": scores}
            log.append(row)
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()
                              if k != "scores"}), flush=True)
            if ratio > best["ratio"]:
                best.update(ratio=ratio, steps=self.num_timesteps)
                export(self.model, policy_path, {"trained_steps": self.num_timesteps, "seed": args.seed})

    cb = Evaluator()
    model.learn(total_timesteps=args.steps, callback=cb)
    cb._eval()
    if args.save_sb3:
        model.save(args.save_sb3)
    summary = {"command": f"python scripts/train_ib_demonstrator.py --steps {args.steps} --seed {args.seed}",
               "budget_steps": args.steps, "best_steps": best.get("steps"), "best_worst_ratio": best["ratio"],
               "minutes": (time.time() - t0) / 60, "evaluations": log}
    (args.out / "train_log.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps({k: v for k, v in summary.items() if k != "evaluations"}), flush=True)


if __name__ == "__main__":
    main()
