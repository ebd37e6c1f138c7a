"""The task record every stage of the pipeline shares: what a task is, how to build it, who demonstrates it."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple, Protocol, Sequence

import gymnasium as gym
import numpy as np

from ..errors import FlowDPTError, MissingExtraError


class Demonstrator(Protocol):
    """Maps the current observation to the demonstrator's action. Built per environment so that it may read
    privileged state (a hidden goal, the true state): DPT's demonstrator may see the task. ``reset()`` is called
    after every ``env.reset``; a class that subclasses this protocol explicitly inherits a no-op one."""

    def __call__(self, observation: np.ndarray) -> np.ndarray: ...

    def reset(self) -> None: ...


EnvFactory = Callable[["Task", "int | None"], gym.Env]
DemonstratorFactory = Callable[["Task", gym.Env], Demonstrator]


@dataclass(frozen=True)
class Task:
    """One control task. ``name`` is ``<family>/<task>``; ``group`` names the encoders/head it shares."""

    name: str
    domain: str
    group: str
    split: str  # "train" | "test"
    obs_dim: int | None
    action_dim: int | None
    episode_length: int | None
    reward_scale: float = 1.0
    episode_sparsity: float = 1.0
    random_score: float | None = None
    demonstrator_score: float | None = None
    params: dict[str, Any] = field(default_factory=dict, compare=False)
    extra: str | None = None  # pip extra that provides the suite, e.g. "mujoco"
    aliases: tuple[str, ...] = ()
    reference: dict[str, Any] | None = field(default=None, compare=False)  # the authors' table row, if any
    make_env_fn: EnvFactory | None = field(default=None, compare=False, repr=False)
    make_demonstrator_fn: DemonstratorFactory | None = field(default=None, compare=False, repr=False)

    @property
    def short_name(self) -> str:
        return self.name.split("/", 1)[-1]

    def replace(self, **changes: Any) -> "Task":
        return dataclasses.replace(self, **changes)

    def _need(self, fn: Any, what: str) -> Any:
        if fn is not None:
            return fn
        if self.extra:
            raise MissingExtraError(
                f"task {self.name!r} needs the {self.domain} suite, which is not available here: "
                f"install it with `pip install 'flowdpt[{self.extra}]'`")
        raise FlowDPTError(f"task {self.name!r} has no {what}: it is catalogued for its metadata only")

    def make_env(self, seed: int | None = None) -> gym.Env:
        return self._need(self.make_env_fn, "environment")(self, seed)

    def make_demonstrator(self, env: gym.Env) -> Demonstrator:
        return self._need(self.make_demonstrator_fn, "demonstrator")(self, env)

    @property
    def runnable(self) -> bool:
        return self.make_env_fn is not None

    def metadata(self) -> dict[str, Any]:
        """The task's fields as stored in dataset JSON and checkpoint metadata."""
        return {
            "task_name": self.name, "domain": self.domain, "group_name": self.group, "split": self.split,
            "type": "default" if self.split == "train" else "test",
            "observation_shape": {"proprio": [self.obs_dim]}, "action_dim": self.action_dim,
            "action_type": "continuous", "episode_length": self.episode_length,
            "reward_scale": self.reward_scale, "episode_sparsity": self.episode_sparsity,
            "random_score": self.random_score, "demonstrator_score": self.demonstrator_score,
            "params": _jsonable(self.params),
        }


class Episode(NamedTuple):
    """One finished episode: its return, its length and the last step's info."""
    ret: float
    steps: int
    info: dict


def policy_episodes(env: gym.Env, policy: Callable[[np.ndarray], Any], episodes: int, seed: int) -> list[Episode]:
    """Run ``policy`` (observation -> action) for ``episodes`` episodes, reset with seeds seed, seed+1, ...,
    calling ``policy.reset()`` before each where it exists. (The agent's batched evaluation is
    ``flowdpt.evaluation.rollout.run_episodes``.)"""
    out = []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        if hasattr(policy, "reset"):
            policy.reset()
        total, n, done, info = 0.0, 0, False, {}
        while not done:
            obs, r, term, trunc, info = env.step(policy(obs))
            total, n = total + float(r), n + 1
            done = term or trunc
        out.append(Episode(total, n, info))
    return out


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


def ring_split(n_train: int, n_test: int) -> tuple[list[float], list[float]]:
    """Angles (degrees) of a family's tasks round a ring: ``n_train`` training angles on a regular grid and
    ``n_test`` held-out angles half-way between two training ones, spread round the ring."""
    train = [360.0 * k / n_train for k in range(n_train)]
    test = [360.0 * (k + 0.5) / n_train for k in range(0, n_train, n_train // n_test)]
    return train, test


def halfway_round(names: Sequence[str], name: str) -> str | None:
    """The name half-way round ``names`` (one group's task names) from ``name``, in sorted order: the "other
    task" of the wrong-prompt controls, in evaluation and in training's context gain, as unlike ``name`` as the
    group's naming allows (neighbours are often similar). None when ``name`` is alone or not among ``names``."""
    ring = sorted(names)
    if len(ring) < 2 or name not in ring:
        return None
    return ring[(ring.index(name) + len(ring) // 2) % len(ring)]
