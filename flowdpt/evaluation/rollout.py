"""Running an Agent in real environments: online (empty context that grows) and offline (fixed prompt). Each
task's ``seeds`` envs, and several tasks of one group, share one batched forward per step; an env that finishes
its episodes drops out (its context stops growing), so contexts in a batch can differ in length."""
from __future__ import annotations

from functools import partial
from typing import Any, Sequence

import numpy as np

from ..tasks import Task
from .scores import normalize


def _make_task_env(task_name: str, seed: int, plugins: tuple[str, ...] = ()):
    """Module-level (picklable) env factory for subprocess environments."""
    from ..tasks import get_task, load_plugins
    load_plugins(plugins)
    return get_task(task_name).make_env(seed)


class _ProcessEnvs:
    """Each (task, seed) env in its own process (AsyncVectorEnv), for suites of one simulator per process
    (MetaDrive). A vector env steps all its members, so finished ones get a mid-box action, then ignored."""

    def __init__(self, pairs: Sequence[tuple[Task, int]], plugins: tuple[str, ...]):
        import gymnasium as gym
        fns = [partial(_make_task_env, t.name, s, plugins) for t, s in pairs]
        self.vec = gym.vector.AsyncVectorEnv(fns, context="spawn", shared_memory=False,
                                             autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        space = self.vec.single_action_space
        self.idle = ((np.asarray(space.low) + np.asarray(space.high)) / 2).astype(np.float32)
        self.seeds = [s for _, s in pairs]

    def reset(self) -> np.ndarray:
        return np.asarray(self.vec.reset(seed=self.seeds)[0], np.float32)

    def step(self, acts: np.ndarray, active: np.ndarray, again: np.ndarray):
        acts = np.where(active[:, None], np.nan_to_num(acts), self.idle[None]).astype(np.float32)
        obs, r, term, trunc, _ = self.vec.step(acts)
        return np.asarray(obs, np.float32), np.asarray(r, np.float32), np.asarray(term | trunc, bool)

    def close(self) -> None:
        self.vec.close()


class _LocalEnvs:
    """The (task, seed) environments in this process, stepped one after another (no IPC cost)."""

    def __init__(self, pairs: Sequence[tuple[Task, int]]):
        self.envs, self.seeds = [t.make_env(s) for t, s in pairs], [s for _, s in pairs]

    def reset(self) -> np.ndarray:
        return np.stack([np.asarray(e.reset(seed=s)[0], np.float32) for e, s in zip(self.envs, self.seeds)])

    def step(self, acts: np.ndarray, active: np.ndarray, again: np.ndarray):
        """``again``: envs to reset at an episode end (not after the last: e.g. EnergyPlus resets take seconds)."""
        n = len(self.envs)
        obs = np.zeros((n, self.envs[0].observation_space.shape[0]), np.float32)
        rews, dones = np.zeros(n, np.float32), np.zeros(n, bool)
        for i in np.flatnonzero(active):
            o, r, term, trunc, _ = self.envs[i].step(acts[i])
            rews[i], dones[i] = r, term or trunc
            obs[i] = self.envs[i].reset()[0] if dones[i] and again[i] else o
        return obs, rews, dones

    def close(self) -> None:
        for e in self.envs:
            e.close()


def run_episodes(agent, task: Task, episodes: int, seeds: int, prompt=None, seed0: int = 0,
                 processes: bool | None = None, plugins: tuple[str, ...] = ()) -> np.ndarray:
    """Returns raw returns of shape (seeds, episodes). Env i is seeded with seed0 + i. ``processes``: run each
    env in a worker process (None: where the task's suite allows one simulator per process only)."""
    return run_batch(agent, [task], episodes, seeds, None if prompt is None else [prompt], seed0, processes,
                     plugins)[0]


def run_batch(agent, tasks: Sequence[Task], episodes: int, seeds: int, prompts: Sequence | None = None,
              seed0: int = 0, processes: bool | None = None, plugins: tuple[str, ...] = ()) -> list[np.ndarray]:
    """``run_episodes`` for several tasks of one group, one forward per step for all: each task's envs, noise
    and returns are those it gets alone (up to float rounding). Returns one (seeds, episodes) array per task."""
    if processes is None:
        processes = any(t.params.get("env_per_process") for t in tasks)
    pairs = [(t, seed0 + i) for t in tasks for i in range(seeds)]
    envs = _ProcessEnvs(pairs, plugins) if processes else _LocalEnvs(pairs)
    n = len(pairs)
    try:
        noise_seeds = [seed0 * 7919 + i for _ in tasks for i in range(seeds)]
        agent.reset([t.name for t in tasks], prompt=prompts, num_envs=seeds, seeds=noise_seeds)
        obs = envs.reset()
        returns = np.zeros((n, episodes))
        ep = np.zeros(n, int)
        while (ep < episodes).any():
            active = ep < episodes
            acts = agent.act(obs, active=active)
            new_obs, rews, dones = envs.step(acts, active, ep < episodes - 1)
            dones &= active
            returns[active, ep[active]] += rews[active]
            obs[active] = new_obs[active]
            agent.observe(np.where(active, rews, 0.0), dones)
            ep += dones
    finally:
        envs.close()
    return [returns[k * seeds:(k + 1) * seeds] for k in range(len(tasks))]


def records_from_returns(task: Task, returns: np.ndarray, random_score: float, demonstrator_score: float,
                         **extra: Any) -> list[dict[str, Any]]:
    norm = normalize(returns, random_score, demonstrator_score)
    return [{"task": task.name, "family": task.domain, "split": task.split, "seed": int(s), "episode": int(e + 1),
             "raw": float(returns[s, e]), "normalized": float(norm[s, e]), **extra}
            for s in range(returns.shape[0]) for e in range(returns.shape[1])]
