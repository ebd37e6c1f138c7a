"""Gymnasium's ``check_env`` and a determinism check of our own, for one task of a suite (not a test module:
``test_env_checks.py``, ``test_kinetix.py`` and ``tests/reliability/check_envs.py`` call it).

The determinism check runs one seeded action sequence for ``steps`` steps (an episode that ends is reset with
the next seed) twice: on the env ``check_env`` has just used, reset with the seed, and on a fresh env of the
same task. Observations, rewards, terminated and truncated must be equal, bit for bit: a seeded collection or
evaluation repeats exactly only if they are.
"""
from __future__ import annotations

import hashlib
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium.utils.env_checker import check_env

from flowdpt.tasks import get_task


@dataclass
class EnvCheck:
    task: str
    api: str | None        # None: check_env not run; "ok"; else the first line of its error
    deterministic: bool
    difference: str        # where the two runs first differ ("" when they do not)


def rollout(env: Any, seed: int, steps: int) -> list[tuple]:
    """Transitions of one seeded action sequence (uniform in the action box, from its own generator)."""
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    obs, _ = env.reset(seed=seed)
    out: list[tuple] = [("reset", np.array(obs))]
    episode = 0
    for _ in range(steps):
        action = rng.uniform(low, high).astype(env.action_space.dtype)
        obs, reward, term, trunc, _ = env.step(action)
        out.append((np.array(obs), float(reward), bool(term), bool(trunc)))
        if term or trunc:
            episode += 1
            obs, _ = env.reset(seed=seed + episode)
            out.append(("reset", np.array(obs)))
    return out


def first_difference(a: list[tuple], b: list[tuple]) -> str:
    """Where two rollouts first differ, in words; "" when they are equal."""
    for i, (x, y) in enumerate(zip(a, b)):
        x_reset, y_reset = isinstance(x[0], str), isinstance(y[0], str)
        if x_reset or y_reset:
            if not (x_reset and y_reset) or not np.array_equal(x[1], y[1]):
                return f"the reset at transition {i}"
            continue
        if not np.array_equal(x[0], y[0]):
            return f"transition {i}: observation (max difference {np.max(np.abs(x[0] - y[0])):.3g})"
        if x[1:] != y[1:]:
            return f"transition {i}: reward/terminated/truncated {x[1:]} vs {y[1:]}"
    return "" if len(a) == len(b) else f"length {len(a)} vs {len(b)}"


def digest(transitions: list[tuple]) -> str:
    """One SHA-256 over a rollout, to compare rollouts made in two processes."""
    h = hashlib.sha256()
    for t in transitions:
        for v in t:
            h.update(np.asarray(v).tobytes() if not isinstance(v, str) else v.encode())
    return h.hexdigest()


def check_task_env(name: str, *, steps: int, seed: int = 0, api: bool = True) -> EnvCheck:
    """``check_env`` on the task's env (unless ``api`` is False: where its dozen resets cost minutes), then
    the determinism check on that env and on a fresh one. Envs are made and closed one at a time (MetaDrive
    allows one engine per process)."""
    task = get_task(name)
    env = task.make_env(seed)
    verdict = None
    try:
        if api:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # its advice (infinite bounds, wrappers) is not a failure
                try:
                    check_env(env, skip_render_check=True, skip_close_check=True)
                    verdict = "ok"
                except Exception as e:  # noqa: BLE001  (the verdict is reported, not raised)
                    verdict = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
        used = rollout(env, seed, steps)
    finally:
        env.close()
    env = task.make_env(seed)
    try:
        fresh = rollout(env, seed, steps)
    finally:
        env.close()
    diff = first_difference(used, fresh)
    return EnvCheck(name, verdict, not diff, diff)
