"""``industrial_benchmark``: the Industrial Benchmark at 21 stationary setpoints (0, 5, ..., 100).

As the authors' tasks: ``industrial-benchmark-{p}-v1``, setpoints <= 75 train, >= 80 test. The demonstrator is one
setpoint-conditioned SB3 PPO policy (``scripts/train_ib_demonstrator.py``) shipped as a small numpy MLP
(``data/ib/ppo_policy.npz``) that reads the simulator's true state, so running it needs neither SB3 nor torch.
Needs ``industrial-benchmark-python`` and scipy (``pip install 'flowdpt[ib]'``)."""
from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from ...errors import FlowDPTError
from . import package_json
from ..base import Demonstrator, Task
from ..registry import register_family
from ._ib_env import EPISODE_LENGTH, REWARD_DIVISOR, IndustrialBenchmarkEnv, policy_features
from ._ib_policy import MLPPolicy

EXTRA = "ib"
SETPOINTS = tuple(range(0, 101, 5))
TEST_FROM = 80
GROUP = "industrial_benchmark_overall"


def _tasks() -> list[Task]:
    scores = package_json("data/ib/scores.json")
    out = []
    for p in SETPOINTS:
        name = f"industrial-benchmark-{p}-v1"
        s = scores.get(name, {})
        out.append(Task(
            name=f"industrial_benchmark/{name}", domain="industrial_benchmark", group=GROUP,
            split="test" if p >= TEST_FROM else "train", obs_dim=6, action_dim=3, episode_length=EPISODE_LENGTH,
            reward_scale=1.0, episode_sparsity=1.0, random_score=s.get("random_score"),
            demonstrator_score=s.get("demonstrator_score"),
            params={"setpoint": p, "reward_divisor": REWARD_DIVISOR}, aliases=(name,)))
    return out


def _make_env(task: Task, seed: int | None) -> gym.Env:
    return IndustrialBenchmarkEnv(task.params["setpoint"], episode_length=task.episode_length,
                                  reward_divisor=task.params.get("reward_divisor", REWARD_DIVISOR), seed=seed)


class PPODemonstrator(Demonstrator):
    """The exported PPO actor on the simulator's privileged features (deterministic mean action)."""

    _shared: Any = None  # the weights, loaded once per process

    def __init__(self, env: gym.Env, policy: Any = None):
        base = env.unwrapped
        if not isinstance(base, IndustrialBenchmarkEnv):
            raise FlowDPTError(f"the IB demonstrator needs an IndustrialBenchmarkEnv, got {type(base).__name__}")
        if policy is None:
            if PPODemonstrator._shared is None:
                PPODemonstrator._shared = MLPPolicy.load()
            policy = PPODemonstrator._shared
        self.base, self.policy = base, policy

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        return self.policy(policy_features(self.base.ids))


def _make_demonstrator(task: Task, env: gym.Env) -> PPODemonstrator:
    return PPODemonstrator(env)


# register_family loads the authors' table first, so a direct import of this module replaces its rows too
register_family("industrial_benchmark", _tasks(), _make_env, _make_demonstrator, extra=EXTRA, replace=True)
