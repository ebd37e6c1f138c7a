"""Analytic demonstrators for the built-in families: a goal seeker, an obstacle detour and discrete-time LQR."""
from __future__ import annotations

import math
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


def segment_hits_disk(p: np.ndarray, q: np.ndarray, center: np.ndarray, radius: float) -> bool:
    """Whether the segment p -> q comes within ``radius`` of ``center`` (a step cannot jump an obstacle)."""
    p, q, center = (np.asarray(x, np.float64) for x in (p, q, center))
    d = q - p
    L2 = float(d @ d)
    s = 0.0 if L2 == 0.0 else float(np.clip((center - p) @ d / L2, 0.0, 1.0))
    return float(np.linalg.norm(p + s * d - center)) < radius


class DetourSeeker:
    """Goes to a goal round a disk, on one side: the shortest path's tangent rule on a disk of ``radius``
    (the obstacle plus a margin), then straight to the goal and stop on it.

    The side is a coin tossed at every ``reset`` (from ``rng_fn()``, the environment's generator, so an episode's
    side follows from its reset seed) and used while the position is within ``axis_band`` of the obstacle-goal
    axis, where both detours are (nearly) equally long; further off the axis the side is the one the position is
    on. So the action is bimodal on the axis only, and a state off it tells which detour is being taken.
    """

    def __init__(self, goal: np.ndarray, center: np.ndarray, radius: float, step_size: float, *,
                 axis_band: float, fork_angle: float, rng_fn: Callable[[], np.random.Generator]):
        self.goal, self.center = np.asarray(goal, np.float64), np.asarray(center, np.float64)
        self.radius, self.step_size, self.axis_band, self.rng_fn = float(radius), float(step_size), axis_band, rng_fn
        self.fork_angle = float(fork_angle)
        u = self.goal - self.center
        u = u / np.linalg.norm(u)
        self.normal = np.array([-u[1], u[0]])  # the left of the axis, seen from the obstacle towards the goal
        self.side = 1

    def reset(self) -> None:
        self.side = 1 if self.rng_fn().random() < 0.5 else -1

    def side_at(self, position: np.ndarray) -> int:
        """+1: round the left, -1: the right; the coin's side within the axis band."""
        off = float(self.normal @ (np.asarray(position, np.float64)[:2] - self.center))
        return self.side if abs(off) <= self.axis_band else (1 if off > 0 else -1)

    def action(self, position: np.ndarray, side: int) -> np.ndarray:
        """The action at ``position`` going round on ``side``, whatever the coin says."""
        p = np.asarray(position, np.float64)[:2]
        if not segment_hits_disk(p, self.goal, self.center, self.radius):
            delta = (self.goal - p) / self.step_size
            return (delta / max(1.0, float(np.linalg.norm(delta)))).astype(np.float32)
        v = self.center - p
        d = float(np.linalg.norm(v))
        if abs(float(self.normal @ (p - self.center))) <= self.axis_band and float(v @ (self.goal - self.center)) > 0:
            ang = side * self.fork_angle  # on the axis, in front of the obstacle: the fork
        else:  # outside the disk: along its tangent on that side; inside the margin: round it, a little outwards
            ang = side * (math.asin(self.radius / d) if d > self.radius else math.pi / 2 + 0.3)
        c, s = math.cos(ang), math.sin(ang)
        return (np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]]) / d).astype(np.float32)

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        return self.action(observation, self.side_at(observation))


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
