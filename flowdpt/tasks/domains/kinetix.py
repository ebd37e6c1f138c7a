"""``kinetix``: the authors' 48 hand-designed Kinetix levels (REFERENCE 4.8), symbolic-flat, continuous actions.

Each task is one level file of the ``kinetix-env`` wheel: ``kinetix/s-h0-weak-thrust-v1`` is
``levels/s/h0_weak_thrust.json``; the size prefix picks the engine and the group (``kinetix-s/m/l``).
``SYMBOLIC_FLAT`` observations have one length per size (s 140, m 247, l 679), which fits the per-size groups (the
entity observation is a dict our MLP encoders cannot take); 6 continuous actions in [-1, 1], as the flow head needs.
Episodes: 256 steps at most, ending +1 when a green shape touches a blue one, -1 when it touches a red one; no dense
reward (the authors' scores are success-based). A level always starts from the same state, so ``reset(seed=)`` only
seeds the action space. JAX is imported only when an env is made; step and reset are compiled once per size and
process (10-25 s each on 2 cores), shared by the size's levels (the level is the reset state, not a constant), and
cached on disk (``$FLOWDPT_JAX_CACHE``, default ``~/.cache/flowdpt/jax``). Demonstrators: PPO actors trained here
(``flowdpt demonstrators train``), shipped as ``data/kinetix/<level>.npz``; collection skips a level without one."""
from __future__ import annotations

import difflib
import functools
import os
from importlib import resources
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from ...errors import FlowDPTError, MissingExtraError
from . import package_json
from ..base import Task
from .. import registry

DOMAIN = "kinetix"
EXTRA = "kinetix"
VERSION = "3.0.2"
INSTALL_HINT = (f"pip install 'flowdpt[kinetix]' && pip install --no-deps kinetix-env=={VERSION} gymnax==1.0.1 "
                "(kinetix-env's own pins would downgrade gymnasium; see docs/domains/kinetix.md)")
SIZES = ("s", "m", "l")
OBS_DIMS = {"s": 140, "m": 247, "l": 679}
ACTION_DIM = 6
EPISODE_LENGTH = 256
SCORES_FILE = "data/kinetix/scores.json"
WEIGHTS_DIR = "data/kinetix"
TEST_TASKS = {"s-h8-unicycle-balance-v1", "m-h14-thrustblock-v1", "m-arm-hard-v1", "l-hard-pinball-v1",
              "l-mjc-walker-v1", "l-hard-lunar-lander-v1"}


def level_file(task_name: str) -> str:
    """The wheel's level name of an authors' task name: ``s-h0-weak-thrust-v1`` -> ``s/h0_weak_thrust``."""
    short = task_name.split("/", 1)[-1]
    stem = short[:-3] if short.endswith("-v1") else short
    size, _, rest = stem.partition("-")
    if size not in SIZES or not rest:
        raise FlowDPTError(f"{task_name!r} is not a Kinetix level name: expected '<s|m|l>-<level>-v1'")
    return f"{size}/{rest.replace('-', '_')}"


# ------------------------------------------------------------------------------------------ JAX, lazily
def import_kinetix(what: str = "Kinetix") -> Any:
    """Import JAX and kinetix (once), with the persistent compilation cache switched on."""
    try:
        import jax
        import kinetix.environment  # noqa: F401
        import kinetix.util.saving  # noqa: F401
    except ImportError as e:
        raise MissingExtraError(f"{what} needs the Kinetix suite ({e}); install it with {INSTALL_HINT}") from e
    if not jax.config.jax_compilation_cache_dir:
        cache = os.environ.get("FLOWDPT_JAX_CACHE", str(Path.home() / ".cache" / "flowdpt" / "jax"))
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return jax


def levels_root() -> Path:
    """The directory of the level files inside the installed wheel."""
    import_kinetix()
    import kinetix
    return Path(kinetix.__file__).parent / "levels"


def available_levels() -> list[str]:
    return sorted(f"{p.parent.name}/{p.stem}" for p in levels_root().glob("*/*.json"))


@functools.lru_cache(maxsize=None)
def level_state(level: str) -> Any:
    """The level's start state, expanded to its size's engine (a pytree of JAX arrays); cached per process."""
    jax = import_kinetix()
    from kinetix.environment import static_env_params_from_size
    from kinetix.util.saving import load_evaluation_levels
    size = level.split("/", 1)[0]
    path = levels_root() / f"{level}.json"
    if size not in SIZES or not path.is_file():
        close = difflib.get_close_matches(level, available_levels(), n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else ""
        raise FlowDPTError(f"Kinetix level {level!r} is not in the installed kinetix-env wheel (no {path}){hint}")
    stacked, _ = load_evaluation_levels([level], static_env_params_override=static_env_params_from_size(size))
    return jax.tree.map(lambda x: x[0], stacked)


def make_engine(size: str, dense_reward_scale: float = 0.0, auto_reset: bool = False) -> Any:
    """A Kinetix env of one level size, with no reset function of its own: reset takes the level's state."""
    import_kinetix()
    from kinetix.environment import (ActionType, EnvParams, ObservationType, make_kinetix_env,
                                     static_env_params_from_size)
    env = make_kinetix_env(action_type=ActionType.CONTINUOUS, observation_type=ObservationType.SYMBOLIC_FLAT,
                           reset_fn=None, env_params=EnvParams(dense_reward_scale=dense_reward_scale),
                           static_env_params=static_env_params_from_size(size), auto_reset=auto_reset)
    return env, EnvParams(dense_reward_scale=dense_reward_scale)


@functools.lru_cache(maxsize=None)
def _compiled(size: str) -> tuple[Any, Any]:
    """(reset, step) of one size, jitted once per process and shared by all its levels."""
    jax = import_kinetix()
    env, params = make_engine(size)

    @jax.jit
    def reset(state):
        return env.get_obs(state), state

    @jax.jit
    def step(key, state, action):
        obs, state, reward, done, info = env.step(key, state, action, params)
        return obs, state, reward, done, info["GoalR"], state.timestep

    return reset, step


class KinetixTaskEnv(gym.Env):
    """One Kinetix level behind the Gymnasium API (numpy in, numpy out)."""

    def __init__(self, level: str, seed: int | None = None):
        jax = import_kinetix()
        self.level = level
        self.size = level.split("/", 1)[0]
        self._start = level_state(level)
        self._reset, self._step = _compiled(self.size)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIMS[self.size],), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self._jax = jax
        self._key = jax.random.PRNGKey(0 if seed is None else seed)
        self._state = None
        if seed is not None:
            self.action_space.seed(seed)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._key = self._jax.random.PRNGKey(seed)
            self.action_space.seed(seed)
        obs, self._state = self._reset(self._start)
        return np.asarray(obs, np.float32), {}

    def step(self, action):
        if self._state is None:
            raise FlowDPTError(f"kinetix/{self.level}: step() before reset()")
        self._key, key = self._jax.random.split(self._key)
        a = np.clip(np.asarray(action, np.float32).reshape(ACTION_DIM), -1.0, 1.0)
        obs, self._state, reward, done, goal, t = self._step(key, self._state, a)
        done, t = bool(done), int(t)
        truncated = done and t >= EPISODE_LENGTH and float(reward) == 0.0
        info = {"success": float(bool(goal))} if done else {}
        return np.asarray(obs, np.float32), float(reward), done and not truncated, truncated, info


# ------------------------------------------------------------------------------------------ demonstrators
def actor_resource(task_short: str) -> Any:
    return resources.files("flowdpt.tasks.domains").joinpath(f"{WEIGHTS_DIR}/{task_short}.npz")


def has_demonstrator(task_short: str) -> bool:
    return actor_resource(task_short).is_file()


def _make_demonstrator(task: Task, env: gym.Env):
    from ..actor import NumpyActor
    res = actor_resource(task.short_name)
    if not res.is_file():
        raise FlowDPTError(f"task {task.name!r}: no demonstrator is shipped for this level; train one with "
                           f"`flowdpt demonstrators train --env {task.name}` and put the .npz in "
                           f"flowdpt/tasks/domains/{WEIGHTS_DIR}/")
    return NumpyActor.load(res)


def _make_env(task: Task, seed: int | None) -> KinetixTaskEnv:
    return KinetixTaskEnv(task.params["level"], seed=seed)


# ------------------------------------------------------------------------------------------ the task table
def measured_scores() -> dict[str, dict[str, Any]]:
    return package_json(SCORES_FILE)


def _tasks() -> list[Task]:
    scores = measured_scores()
    out = []
    for ref in registry.select_tasks("kinetix/*"):
        short = ref.short_name
        level = level_file(short)
        size = level[0]
        s = scores.get(ref.name, {})
        params: dict[str, Any] = {"level": level, "size": size, "observation": "symbolic_flat",
                                  "action": "continuous", "dense_reward_scale": 0.0}
        if not has_demonstrator(short):
            params["unavailable"] = (f"no demonstrator is shipped for {level}; train one with "
                                     f"`flowdpt demonstrators train --env {ref.name}`")
        out.append(Task(
            name=ref.name, domain=DOMAIN, group=f"kinetix-{size}",
            split="test" if short in TEST_TASKS else "train", obs_dim=OBS_DIMS[size], action_dim=ACTION_DIM,
            episode_length=EPISODE_LENGTH, reward_scale=ref.reward_scale, episode_sparsity=ref.episode_sparsity,
            random_score=s.get("random_score", ref.random_score),
            demonstrator_score=s.get("demonstrator_score", ref.demonstrator_score),
            params=params, aliases=ref.aliases))
    return out


registry.register_family(DOMAIN, _tasks(), _make_env, _make_demonstrator, extra=EXTRA, replace=True)
