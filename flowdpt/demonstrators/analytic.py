"""Analytic demonstrators for the built-in families: a goal seeker and discrete-time LQR."""
from __future__ import annotations

from typing import Callable

import numpy as np
import scipy.linalg


class GoalSeeker:
    """Heads straight for a goal it is told about, at full speed, and stops on it.

    ``goal_fn`` reads the (privileged) goal from the environment each call, so one seeker serves every reset.
    """

    def __init__(self, goal_fn: Callable[[], np.ndarray], step_size: float):
        self.goal_fn, self.step_size = goal_fn, float(step_size)

    def reset(self) -> None:
        pass

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        delta = (np.asarray(self.goal_fn(), np.float64) - observation[:2]) / self.step_size
        peak = np.abs(delta).max()
        if peak > 1.0:  # keep the direction, respect the action box [-1, 1]
            delta = delta / peak
        return delta.astype(np.float32)


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Infinite-horizon discrete LQR gain K (u = -K x), from scipy's discrete algebraic Riccati solver."""
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


class LQRController:
    """State-feedback u = clip(-K x) on the true state, with K from the task's hidden A, B."""

    def __init__(self, A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, low: float = -1.0,
                 high: float = 1.0, state_fn: Callable[[np.ndarray], np.ndarray] | None = None):
        self.K = lqr_gain(A, B, Q, R)
        self.low, self.high, self.state_fn = low, high, state_fn

    def reset(self) -> None:
        pass

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        x = self.state_fn(observation) if self.state_fn else observation
        return np.clip(-self.K @ x, self.low, self.high).astype(np.float32)
