"""Prompts for offline evaluation: fixed context transitions from a dataset or from demonstrator rollouts.
Each also carries ``step_nums`` (0 at an episode's first step), which only an AD agent reads."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DatasetError
from .catalog import scan
from .format import read_history


def prompt_from_dataset(root: str | Path, task: str, count: int) -> dict[str, np.ndarray]:
    """The last ``count`` transitions of ``task``'s first history (the demonstrator-like end of a CND history)."""
    hits = [t for t in scan(root) if t.name == task]
    if not hits:
        raise DatasetError(f"{root}: no data for task {task!r} to build a prompt from")
    h = read_history(hits[0].files[0].path)
    n = len(h["reward"])
    if count > n:
        raise DatasetError(f"{task}: a prompt of {count} transitions asked, the history has {n}")
    sl = slice(n - count, n)
    return {"observations": h["observation"][sl], "actions": h["action"][sl], "rewards": h["reward"][sl],
            "step_nums": h["step_num"][sl]}


def prompt_from_demonstrator(task, count: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Roll the task's demonstrator for ``count`` transitions (whole episodes, the last one cut)."""
    env = task.make_env(seed)
    demo = task.make_demonstrator(env)
    rows, ep = [], 0  # (observation, action, reward, step within the episode)
    while len(rows) < count:
        obs, _ = env.reset(seed=seed + ep)
        demo.reset()
        done, t = False, 0
        while not done and len(rows) < count:
            a = np.asarray(demo(obs), np.float32)
            o = np.asarray(obs, np.float32)
            obs, r, term, trunc, _ = env.step(a)
            rows.append((o, a, float(r), t))
            t += 1
            done = term or trunc
        ep += 1
    env.close()
    obs_l, act_l, rew_l, step_l = zip(*rows)
    return {"observations": np.stack(obs_l), "actions": np.stack(act_l), "rewards": np.asarray(rew_l, np.float32),
            "step_nums": np.asarray(step_l, np.int64)}
