"""``detour``: a 2-D point mass must go round an obstacle to a hidden goal: the multimodal built-in family.

Episodes start at the centre; the goal lies on a ring, in a direction per task, and a round obstacle sits right in
front of the start. The demonstrator goes round it on the left or the right (mirror-image detours of one length):
on the start-goal axis it forks at ``FORK_DEG`` either side, the side a coin tossed per episode; off the axis it
keeps to its side. So at the start its action has two modes whose mean points into the obstacle: a unimodal head
that averages them walks into it, and hitting the obstacle ends the episode. Once a step has gone to one side the
state says which detour is taken: the multimodality is at the decision state, which is why the obstacle is close
to the start (a first step that does not commit hits it). The agent observes its position only (the prompt tells
tasks apart); reward: ``max(0, 1 - distance to goal / RING_RADIUS)``."""
from __future__ import annotations

import math
from typing import Callable

import gymnasium as gym
import numpy as np

from .base import Task, ring_split
from .registry import register_family

RING_RADIUS = 0.75      # goal distance from the start
OBSTACLE_RADIUS = 0.2
OBSTACLE_GAP = 0.07     # start to obstacle edge: less than the forward part of the mean of the two fork actions
CLEARANCE = 0.08        # the demonstrator's margin round the obstacle once it has forked
STEP_SIZE = 0.2
FORK_DEG = 60.0         # the fork actions' angle either side of the direction to the obstacle
AXIS_BAND = 0.05        # |lateral offset| from the start-goal axis within which the demonstrator tosses its coin
EPISODE_LENGTH = 16
N_TRAIN, N_TEST = 32, 8
START = (0.0, 0.0)


def segment_hits_disk(p: np.ndarray, q: np.ndarray, center: np.ndarray, radius: float) -> bool:
    """Whether the segment p -> q comes within ``radius`` of ``center`` (a step cannot jump an obstacle)."""
    p, q, center = (np.asarray(x, np.float64) for x in (p, q, center))
    d = q - p
    L2 = float(d @ d)
    s = 0.0 if L2 == 0.0 else float(np.clip((center - p) @ d / L2, 0.0, 1.0))
    return float(np.linalg.norm(p + s * d - center)) < radius


class DetourSeeker:
    """Goes round a disk of ``radius`` (the obstacle plus a margin) on one side, along its tangent, then straight
    to the goal. The side is a coin tossed at every ``reset`` from ``rng_fn()`` (the env's generator, so it follows
    from the reset seed), used within ``axis_band`` of the axis, where both detours are about equally long."""

    def __init__(self, goal: np.ndarray, center: np.ndarray, radius: float, step_size: float, *,
                 axis_band: float, fork_angle: float, rng_fn: Callable[[], np.random.Generator]):
        self.goal, self.center = np.asarray(goal, np.float64), np.asarray(center, np.float64)
        self.radius, self.step_size, self.axis_band, self.rng_fn = float(radius), float(step_size), axis_band, rng_fn
        self.fork_angle = float(fork_angle)
        u = (self.goal - self.center) / np.linalg.norm(self.goal - self.center)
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


class DetourEnv(gym.Env):
    """Point mass in [-1, 1]^2 from ``START``; goal and obstacle hidden; touching the obstacle terminates."""

    def __init__(self, goal, obstacle, *, obstacle_radius: float = OBSTACLE_RADIUS, step_size: float = STEP_SIZE,
                 episode_length: int = EPISODE_LENGTH, seed: int | None = None):
        self.goal = np.asarray(goal, np.float64)
        self.obstacle = np.asarray(obstacle, np.float64)
        self.start = np.asarray(START, np.float64)
        self.obstacle_radius, self.step_size, self.episode_length = obstacle_radius, step_size, episode_length
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._np_random, _ = gym.utils.seeding.np_random(seed)
        self.pos = self.start.copy()
        self.t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)  # the start is fixed; the seed drives the demonstrator's coin (DetourSeeker)
        self.pos = self.start.copy()
        self.t = 0
        return self.pos.astype(np.float32), {}

    def step(self, action):
        a = np.clip(np.asarray(action, np.float64).reshape(2), -1.0, 1.0)
        a = a / max(1.0, float(np.linalg.norm(a)))
        new = np.clip(self.pos + self.step_size * a, -1.0, 1.0)
        self.t += 1
        crashed = segment_hits_disk(self.pos, new, self.obstacle, self.obstacle_radius)
        if not crashed:
            self.pos = new
        dist = float(np.linalg.norm(self.pos - self.goal))
        reward = 0.0 if crashed else max(0.0, 1.0 - dist / RING_RADIUS)
        info = {"distance": dist, "crashed": crashed}
        return self.pos.astype(np.float32), reward, crashed, self.t >= self.episode_length, info


def geometry(angle_deg: float) -> tuple[list[float], list[float]]:
    """Goal and obstacle centre of the task whose goal lies at ``angle_deg`` on the ring."""
    u = np.array([math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))])
    start = np.asarray(START)
    return (start + RING_RADIUS * u).tolist(), (start + (OBSTACLE_RADIUS + OBSTACLE_GAP) * u).tolist()


def _make_env(task: Task, seed: int | None) -> gym.Env:
    p = task.params
    return DetourEnv(p["goal"], p["obstacle"], obstacle_radius=p["obstacle_radius"], step_size=p["step_size"],
                     episode_length=task.episode_length, seed=seed)


def _make_demonstrator(task: Task, env: gym.Env) -> DetourSeeker:
    base = env.unwrapped
    return DetourSeeker(base.goal, base.obstacle, base.obstacle_radius + CLEARANCE, base.step_size,
                        axis_band=AXIS_BAND, fork_angle=math.radians(FORK_DEG), rng_fn=lambda: base.np_random)


def _task(split: str, deg: float) -> Task:
    goal, obstacle = geometry(deg)
    return Task(name=f"detour/angle-{deg:05.1f}", domain="detour", group="detour", split=split, obs_dim=2,
                action_dim=2, episode_length=EPISODE_LENGTH, reward_scale=1.0, episode_sparsity=1.0,
                params={"goal": goal, "obstacle": obstacle, "angle_deg": deg, "obstacle_radius": OBSTACLE_RADIUS,
                        "step_size": STEP_SIZE})


def _tasks() -> list[Task]:
    train, test = ring_split(N_TRAIN, N_TEST)
    return [_task(split, deg) for split, angles in (("train", train), ("test", test)) for deg in angles]


register_family("detour", _tasks(), _make_env, _make_demonstrator)
