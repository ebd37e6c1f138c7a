"""``linear-lqr``: x' = A x + B u with a hidden (A, B) per task and an LQR demonstrator.

A is a rotation scaled to a spectral radius in [1.02, 1.1]: open-loop unstable, so doing nothing scores no better
than random actions. B is a random direction, so the sign and axis of the control differ between tasks: no single
feedback law is good on all of them, and the gain must be read from the context. Reward: minus the quadratic cost."""
from __future__ import annotations

from typing import Callable

import gymnasium as gym
import numpy as np
import scipy.linalg

from .base import Demonstrator, Task
from .registry import register_family

STATE_DIM, ACTION_DIM = 2, 1
EPISODE_LENGTH = 50
N_TRAIN, N_TEST = 160, 8
# Held-out systems are indices 32-39 (the first release's, kept so results stay comparable); every other index
# below N_TRAIN + N_TEST trains. 160 training systems, not 32: with few systems the model memorises their gains
# instead of learning to read the gain from its context (in-context regression needs task diversity).
TEST_INDICES = range(32, 32 + N_TEST)
R_COST = 0.1
STATE_BOUND = 5.0


def system(index: int) -> tuple[np.ndarray, np.ndarray]:
    """The (A, B) of task ``index``, fixed by the index alone."""
    rng = np.random.default_rng([7331, index])
    theta, rho, phi = rng.uniform(-0.5, 0.5), rng.uniform(1.02, 1.1), rng.uniform(0.0, 2 * np.pi)
    A = rho * np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    B = np.array([[np.cos(phi)], [np.sin(phi)]])
    return A, B


class LinearLQREnv(gym.Env):
    def __init__(self, A, B, *, episode_length: int = EPISODE_LENGTH, r_cost: float = R_COST, seed: int | None = None):
        self.A, self.B = np.asarray(A, np.float64), np.asarray(B, np.float64)
        self.episode_length, self.r_cost = episode_length, r_cost
        n, m = self.B.shape
        self.observation_space = gym.spaces.Box(-STATE_BOUND, STATE_BOUND, (n,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (m,), np.float32)
        self._np_random, _ = gym.utils.seeding.np_random(seed)
        self.x = np.zeros(n)
        self.t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-1.0, 1.0, self.A.shape[0])
        self.t = 0
        return self.x.astype(np.float32), {}

    def step(self, action):
        u = np.clip(np.asarray(action, np.float64).reshape(self.B.shape[1]), -1.0, 1.0)
        self.x = np.clip(self.A @ self.x + self.B @ u, -STATE_BOUND, STATE_BOUND)
        self.t += 1
        reward = -float(self.x @ self.x + self.r_cost * u @ u)
        return self.x.astype(np.float32), reward, False, self.t >= self.episode_length, {}


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Infinite-horizon discrete LQR gain K (u = -K x), from scipy's discrete algebraic Riccati solver."""
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


class LQRController(Demonstrator):
    """State-feedback u = clip(-K x) on the true state, with K from the task's hidden A, B."""

    def __init__(self, A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, low: float = -1.0,
                 high: float = 1.0, state_fn: Callable[[np.ndarray], np.ndarray] | None = None):
        self.K = lqr_gain(A, B, Q, R)
        self.low, self.high, self.state_fn = low, high, state_fn

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        x = self.state_fn(observation) if self.state_fn else observation
        return np.clip(-self.K @ x, self.low, self.high).astype(np.float32)


def _make_env(task: Task, seed: int | None) -> gym.Env:
    A, B = system(task.params["index"])
    return LinearLQREnv(A, B, episode_length=task.episode_length, seed=seed)


def _make_demonstrator(task: Task, env: gym.Env) -> LQRController:
    base = env.unwrapped
    return LQRController(base.A, base.B, np.eye(STATE_DIM), base.r_cost * np.eye(ACTION_DIM),
                         state_fn=lambda _obs: base.x)


def _tasks() -> list[Task]:
    return [Task(name=f"linear-lqr/sys-{i:03d}", domain="linear-lqr", group="linear-lqr",
                 split="test" if i in TEST_INDICES else "train", obs_dim=STATE_DIM, action_dim=ACTION_DIM,
                 episode_length=EPISODE_LENGTH, reward_scale=0.05, episode_sparsity=1.0, params={"index": i})
            for i in range(N_TRAIN + N_TEST)]


register_family("linear-lqr", _tasks(), _make_env, _make_demonstrator)
