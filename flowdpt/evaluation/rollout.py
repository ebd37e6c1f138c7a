"""Running an Agent in real environments: online (empty context that grows) and offline (fixed prompt).

Each task runs ``seeds`` environments side by side through one batched Agent; an env that finishes its
episodes drops out (its context stops growing), so contexts in a batch can differ in length.
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np

from ..tasks import Task
from .scores import normalize


def run_episodes(agent, task: Task, episodes: int, seeds: int, prompt=None, seed0: int = 0,
                 on_step: Callable[[], None] | None = None) -> np.ndarray:
    """Returns raw returns of shape (seeds, episodes). Env i is seeded with seed0 + i."""
    envs = [task.make_env(seed0 + i) for i in range(seeds)]
    agent.reset(task.name, prompt=prompt, num_envs=seeds, seeds=[seed0 * 7919 + i for i in range(seeds)])
    obs = np.stack([np.asarray(e.reset(seed=seed0 + i)[0], np.float32) for i, e in enumerate(envs)])
    returns = np.zeros((seeds, episodes))
    ep = np.zeros(seeds, int)
    while (ep < episodes).any():
        active = ep < episodes
        acts = agent.act(obs, active=active)
        rews = np.zeros(seeds, np.float32)
        dones = np.zeros(seeds, bool)
        for i in np.flatnonzero(active):
            o, r, term, trunc, _ = envs[i].step(acts[i])
            rews[i], dones[i] = r, term or trunc
            returns[i, ep[i]] += r
            obs[i] = o
        agent.observe(rews, dones)
        for i in np.flatnonzero(dones):
            ep[i] += 1
            if ep[i] < episodes:
                obs[i] = envs[i].reset()[0]
        if on_step:
            on_step()
    for e in envs:
        e.close()
    return returns


def records_from_returns(task: Task, returns: np.ndarray, random_score: float, demonstrator_score: float,
                         **extra: Any) -> list[dict[str, Any]]:
    norm = normalize(returns, random_score, demonstrator_score)
    return [{"task": task.name, "family": task.domain, "split": task.split, "seed": int(s), "episode": int(e + 1),
             "raw": float(returns[s, e]), "normalized": float(norm[s, e]), **extra}
            for s in range(returns.shape[0]) for e in range(returns.shape[1])]
