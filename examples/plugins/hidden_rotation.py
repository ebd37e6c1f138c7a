"""``hidden-rotation``: steer a puck to the origin when the controls are turned by a hidden angle.

A user's own task family, registered through ``register_family`` as any plugin is; flowdpt ships no part of it.

- Observation: the puck's position and velocity (x, y, vx, vy). The target, the origin, is the same in every
  task and every episode starts at a random position at rest.
- Action: a force in [-1, 1]^2. The environment turns it by the task's hidden angle before applying it, so the
  same action pushes the puck a different way in every task. The angle is never observed: a state alone does
  not say which action helps, but a few (observation, action, next observation) steps of the task do.
- Reward: minus the distance to the origin, each step. Episodes are ``EPISODE_LENGTH`` steps.
- Demonstrator: a PD law that knows the angle and turns its wanted force back by it (the direction kept when
  the force is cut to the action box).
- Tasks: 16 training angles on a regular grid round the circle, 8 held-out angles half-way between two of
  them.

Run it from the repository root with either form of ``--plugin``::

    flowdpt --plugin examples/plugins/hidden_rotation.py reproduce --recipe cpu-kinetix \\
        --suites hidden-rotation --out runs/hidden-rotation
    PYTHONPATH=. flowdpt --plugin examples.plugins.hidden_rotation reproduce --recipe cpu-kinetix \\
        --suites hidden-rotation --out runs/hidden-rotation

(A module name must be importable: the ``flowdpt`` script does not put the working directory on
``sys.path``, hence ``PYTHONPATH=.``; a path ending in ``.py`` is imported from where it lies.)
``FLOWDPT_PLUGINS=examples/plugins/hidden_rotation.py`` does the same for the CLI and the Python API.
The report's headline is the model alone (the paper's agent); ``cpu-kinetix``'s retrieval mix (its
``eval.retrieval_lambda``) is scored apart, as the ``mix`` column.
"""
from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from flowdpt.tasks import Task, register_family
from flowdpt.tasks.base import ring_split

FAMILY = "hidden-rotation"
EPISODE_LENGTH = 30
N_TRAIN, N_TEST = 16, 8
FORCE = 0.1        # velocity change of a full action
DAMPING = 0.9      # velocity kept per step
START_BOX = 0.8    # episodes start at rest, uniformly in [-START_BOX, START_BOX]^2
KP, KD = 0.15, 0.6  # the demonstrator's PD gains on position and velocity (per step)


def rotation(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


class HiddenRotationEnv(gym.Env):
    """A damped puck in [-1, 1]^2 whose action is turned by ``angle`` (radians) before it acts."""

    metadata = {"render_modes": []}

    def __init__(self, angle: float, *, episode_length: int = EPISODE_LENGTH, seed: int | None = None):
        self.angle, self.turn = float(angle), rotation(angle)
        self.episode_length = episode_length
        self.observation_space = gym.spaces.Box(-2.0, 2.0, (4,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._np_random, _ = gym.utils.seeding.np_random(seed)
        self.pos, self.vel, self.t = np.zeros(2), np.zeros(2), 0

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.pos, self.vel]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.pos, self.vel, self.t = self.np_random.uniform(-START_BOX, START_BOX, 2), np.zeros(2), 0
        return self._obs(), {}

    def step(self, action):
        a = np.clip(np.asarray(action, np.float64).reshape(2), -1.0, 1.0)
        self.vel = DAMPING * self.vel + FORCE * (self.turn @ a)
        pos = self.pos + self.vel
        wall = np.abs(pos) > 1.0
        self.pos, self.vel[wall] = np.clip(pos, -1.0, 1.0), 0.0  # the walls stop the puck
        self.t += 1
        dist = float(np.linalg.norm(self.pos))
        return self._obs(), -dist, False, self.t >= self.episode_length, {"distance": dist}


class TurnedPD:
    """PD control towards the origin in the world frame, turned back into the task's action frame."""

    def __init__(self, env: HiddenRotationEnv):
        self.env = env

    def reset(self) -> None:
        pass

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        pos, vel = np.asarray(observation[:2], np.float64), np.asarray(observation[2:4], np.float64)
        want = (-KP * pos - KD * vel) / FORCE        # the world-frame action that would act as PD
        a = self.env.turn.T @ want                    # undo the hidden turn
        peak = np.abs(a).max()
        return (a / peak if peak > 1.0 else a).astype(np.float32)


def _make_env(task: Task, seed: int | None) -> gym.Env:
    return HiddenRotationEnv(math.radians(task.params["angle_deg"]), episode_length=task.episode_length, seed=seed)


def _make_demonstrator(task: Task, env: gym.Env) -> TurnedPD:
    return TurnedPD(env.unwrapped)


def _tasks() -> list[Task]:
    train, test = ring_split(N_TRAIN, N_TEST)
    return [Task(name=f"{FAMILY}/angle-{deg:05.1f}", domain=FAMILY, group=FAMILY, split=split, obs_dim=4,
                 action_dim=2, episode_length=EPISODE_LENGTH, reward_scale=1.0, episode_sparsity=1.0,
                 params={"angle_deg": deg})
            for split, angles in (("train", train), ("test", test)) for deg in angles]


register_family(FAMILY, _tasks(), _make_env, _make_demonstrator)
