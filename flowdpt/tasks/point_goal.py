"""``point-goal``: a 2-D point mass looking for a hidden goal on a ring.

The agent sees only its position and starts each episode at a random place. The reward is minus the distance to
the goal, capped at ``reward_radius``: away from the goal every step looks the same, so the goal must be searched
for, and one short episode covers only part of the ring. Remembering where the reward was, across episodes, is
what pays: in-context RL. Held-out goals lie half-way between two training goals."""
from __future__ import annotations

import math
from typing import Callable

import gymnasium as gym
import numpy as np

from .base import Demonstrator, Task, ring_split
from .registry import register_family

RING_RADIUS = 0.6
STEP_SIZE = 0.15
REWARD_RADIUS = 0.25
EPISODE_LENGTH = 20
START_BOX = 0.9  # episodes start uniformly in [-START_BOX, START_BOX]^2
N_TRAIN, N_TEST = 40, 8


class PointGoalEnv(gym.Env):
    """Point mass in [-1, 1]^2; action = displacement / step_size in [-1, 1]^2; goal hidden from the agent."""

    def __init__(self, goal, *, step_size: float = STEP_SIZE, reward_radius: float = REWARD_RADIUS,
                 episode_length: int = EPISODE_LENGTH, start_box: float = START_BOX, seed: int | None = None):
        self.goal = np.asarray(goal, np.float64)
        self.step_size, self.reward_radius = step_size, reward_radius
        self.episode_length, self.start_box = episode_length, start_box
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._np_random, _ = gym.utils.seeding.np_random(seed)
        self.pos = np.zeros(2)
        self.t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-self.start_box, self.start_box, 2)
        self.t = 0
        return self.pos.astype(np.float32), {}

    def step(self, action):
        a = np.clip(np.asarray(action, np.float64).reshape(2), -1.0, 1.0)
        self.pos = np.clip(self.pos + self.step_size * a, -1.0, 1.0)
        self.t += 1
        dist = float(np.linalg.norm(self.pos - self.goal))
        reward = -min(dist, self.reward_radius)
        return self.pos.astype(np.float32), reward, False, self.t >= self.episode_length, {"distance": dist}


class GoalSeeker(Demonstrator):
    """Heads straight for the goal and stops on it; ``goal_fn`` reads it from the env, so one serves every reset."""

    def __init__(self, goal_fn: Callable[[], np.ndarray], step_size: float):
        self.goal_fn, self.step_size = goal_fn, float(step_size)

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        delta = (np.asarray(self.goal_fn(), np.float64) - observation[:2]) / self.step_size
        peak = np.abs(delta).max()
        if peak > 1.0:  # keep the direction, respect the action box [-1, 1]
            delta = delta / peak
        return delta.astype(np.float32)


def _make_env(task: Task, seed: int | None) -> gym.Env:
    p = task.params
    return PointGoalEnv(p["goal"], step_size=p["step_size"], reward_radius=p["reward_radius"],
                        episode_length=task.episode_length, seed=seed)


def _make_demonstrator(task: Task, env: gym.Env) -> GoalSeeker:
    base = env.unwrapped
    return GoalSeeker(lambda: base.goal, base.step_size)


def _tasks() -> list[Task]:
    train, test = ring_split(N_TRAIN, N_TEST)
    return [Task(name=f"point-goal/angle-{deg:05.1f}", domain="point-goal", group="point-goal", split=split,
                 obs_dim=2, action_dim=2, episode_length=EPISODE_LENGTH, reward_scale=1.0 / REWARD_RADIUS,
                 episode_sparsity=1.0,
                 params={"goal": [RING_RADIUS * math.cos(math.radians(deg)), RING_RADIUS * math.sin(math.radians(deg))],
                         "angle_deg": deg, "step_size": STEP_SIZE, "reward_radius": REWARD_RADIUS})
            for split, angles in (("train", train), ("test", test)) for deg in angles]


register_family("point-goal", _tasks(), _make_env, _make_demonstrator)
