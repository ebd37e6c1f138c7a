"""``metaworld``: the 50 Meta-World v3 manipulation tasks (metaworld 3.1.1) under the Vintix II protocol.

Protocol (docs/domains/metaworld.md): 100-step episodes, the time limit reported as ``truncated``; one goal per env
instance, **fixed across resets** (``set_task`` once, with the ``rand_vec`` of a deterministic goal table picked by
``params["goal_index"]`` if set, else ``seed % 50``; Meta-World's gym wrappers, which resample it, are unused); the
goal **hidden** (the last 3 observation entries are zero); ``info["success"]`` *sticky* (1.0 once solved, so the
last step's holds the episode's success). The demonstrator is the class's scripted policy shown the true goal
(privileged, as DPT allows): Meta-World's, or ours (``_metaworld_policies.py``) where that one is too slow.

``metaworld/<class>-v3`` are the ML45 tasks with goals from ``ML45(seed=0)``; ``metaworld-ml1/<class>-v3`` (test)
are the 45 train classes with the held-out goals of ``ML1(<class>, seed=0).test_tasks``, for online ML1 evaluation.
The authors used v2 (a fork on mujoco-py): their v2 names are aliases of the v3 tasks, their metadata kept in
``Task.reference``."""
from __future__ import annotations

import importlib.metadata
import json
import pickle
import warnings
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from ...atomic import atomic_write, cache_dir as flowdpt_cache
from ...errors import FlowDPTError, MissingExtraError
from . import INSTALL_ALL, package_json
from ..base import Demonstrator, Task
from .. import registry

DOMAIN = "metaworld"
ML1_DOMAIN = "metaworld-ml1"
EXTRA = "metaworld"
SUITE_VERSION = "3.1.1"
INSTALL_HINT = f"pip install 'flowdpt[metaworld]' (Meta-World alone), or `{INSTALL_ALL}` (every suite)"
EPISODE_LENGTH = 100
OBS_DIM, ACTION_DIM = 39, 4
N_GOALS = 50
ML45_SEED = 0  # ML45(seed=0): the goals collected histories use
ML1_SEED = 0   # ML1(<class>, seed=0).test_tasks: the held-out goals

CLASSES = (
    "assembly", "basketball", "bin-picking", "box-close", "button-press-topdown", "button-press-topdown-wall",
    "button-press", "button-press-wall", "coffee-button", "coffee-pull", "coffee-push", "dial-turn",
    "disassemble", "door-close", "door-lock", "door-open", "door-unlock", "drawer-close", "drawer-open",
    "faucet-close", "faucet-open", "hammer", "hand-insert", "handle-press-side", "handle-press",
    "handle-pull-side", "handle-pull", "lever-pull", "peg-insert-side", "peg-unplug-side", "pick-out-of-hole",
    "pick-place", "pick-place-wall", "plate-slide-back-side", "plate-slide-back", "plate-slide-side",
    "plate-slide", "push-back", "push", "push-wall", "reach", "reach-wall", "shelf-place", "soccer",
    "stick-pull", "stick-push", "sweep-into", "sweep", "window-close", "window-open",
)
ML45_TEST = ("bin-picking", "box-close", "door-lock", "door-unlock", "hand-insert")
GOALS_FILE = "metaworld_goals.json"
SCORES_FILE = "metaworld_scores.json"


def import_metaworld():
    """Import Meta-World, or raise MissingExtraError saying how to install it."""
    try:
        import metaworld  # noqa: F401
        import metaworld.policies  # noqa: F401
    except ImportError as e:
        raise MissingExtraError(
            f"the Meta-World tasks need metaworld=={SUITE_VERSION}, which is not importable here ({e}); "
            f"install it with {INSTALL_HINT}") from e
    return metaworld


def cache_dir() -> Path:
    """Where built goal tables are cached: under ``$FLOWDPT_CACHE``, else ``~/.cache/flowdpt``."""
    return flowdpt_cache() / f"metaworld-{_installed_version() or SUITE_VERSION}"


def _installed_version() -> str | None:
    try:
        return importlib.metadata.version("metaworld")
    except importlib.metadata.PackageNotFoundError:
        return None


# ---------------------------------------------------------------------------------------------- goal tables
def build_goal_tables() -> dict[str, Any]:
    """Build both goal tables with Meta-World itself (about 30 s for ML45 plus 1-2 s per ML1 class): ``ml45``, for
    every class the 50 ``rand_vec`` of ``ML45(seed=0)`` (its train or test tasks), and ``ml1-test``, for every ML45
    train class the 50 ``rand_vec`` of ``ML1(<class>, seed=0).test_tasks``."""
    mw = import_metaworld()
    ml45 = mw.ML45(seed=ML45_SEED)
    tables: dict[str, Any] = {"metaworld_version": _installed_version(), "ml45_seed": ML45_SEED,
                              "ml1_seed": ML1_SEED, "ml45": {}, "ml1-test": {}}
    for t in list(ml45.train_tasks) + list(ml45.test_tasks):
        tables["ml45"].setdefault(t.env_name, []).append(_rand_vec(t).tolist())
    for c in [c for c in CLASSES if c not in ML45_TEST]:
        name = f"{c}-v3"
        ml1 = mw.ML1(name, seed=ML1_SEED)
        held = [_rand_vec(t) for t in ml1.test_tasks]
        used = np.asarray(tables["ml45"][name])
        for v in held:  # held-out means no collected history can have used it
            if np.min(np.abs(used - v).max(axis=1)) < 1e-9:
                raise FlowDPTError(f"{name}: an ML1 held-out goal coincides with an ML45 goal")
        tables["ml1-test"][name] = [v.tolist() for v in held]
    return tables


def _rand_vec(mw_task) -> np.ndarray:
    return np.asarray(pickle.loads(mw_task.data)["rand_vec"], np.float64)


@lru_cache(maxsize=1)
def goal_tables() -> dict[str, Any]:
    """The goal tables: shipped package data, else the user cache, else built (and cached) once."""
    try:
        return json.loads(resources.files("flowdpt.tasks.domains").joinpath(GOALS_FILE).read_text())
    except (FileNotFoundError, OSError):
        pass
    path = cache_dir() / GOALS_FILE
    if path.exists():
        return json.loads(path.read_text())
    tables = build_goal_tables()
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, json.dumps(tables, separators=(",", ":")))
    return tables


def goals(goal_set: str, env_name: str) -> np.ndarray:
    """The (50, d) array of ``rand_vec`` for one class in ``ml45`` or ``ml1-test``."""
    tables = goal_tables()
    if goal_set not in ("ml45", "ml1-test") or env_name not in tables[goal_set]:
        raise FlowDPTError(f"no goal set {goal_set!r} for {env_name!r}")
    return np.asarray(tables[goal_set][env_name], np.float64)


# ---------------------------------------------------------------------------------------------- environment
class MetaWorldTaskEnv(gym.Env):
    """One Meta-World v3 class with one fixed goal, goal-hidden observations and 100-step episodes."""

    def __init__(self, env_name: str, rand_vec: np.ndarray, *, episode_length: int = EPISODE_LENGTH,
                 hide_goal: bool = True):
        mw = import_metaworld()
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS
        if env_name not in ALL_V3_ENVIRONMENTS:
            raise FlowDPTError(f"{env_name!r} is not a Meta-World v3 environment")
        cls = ALL_V3_ENVIRONMENTS[env_name]
        self.env_name, self.episode_length, self.hide_goal = env_name, int(episode_length), bool(hide_goal)
        self.rand_vec = np.asarray(rand_vec, np.float64)
        base = cls()
        # set_task once: it freezes rand_vec, so every reset restores the same objects and goal.
        base.set_task(mw.types.Task(env_name=env_name, data=pickle.dumps(
            {"rand_vec": self.rand_vec, "env_cls": cls, "partially_observable": True})))
        if not (base._freeze_rand_vec and np.array_equal(base._last_rand_vec, self.rand_vec)):
            raise FlowDPTError(f"{env_name}: set_task did not freeze the goal (Meta-World API changed?)")
        base.max_path_length = max(base.max_path_length, self.episode_length)
        base.reset()  # places objects and goal, so `goal` is defined before the first reset too
        self.base = base
        space = base.sawyer_observation_space
        self.observation_space = gym.spaces.Box(space.low.astype(np.float32), space.high.astype(np.float32),
                                                dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self.t, self.success = 0, False

    @property
    def goal(self) -> np.ndarray:
        """The true goal position (privileged: never part of the agent's observation)."""
        return np.array(self.base._get_pos_goal(), np.float64)

    def _obs(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, np.float32).copy()
        if self.hide_goal:
            obs[-3:] = 0.0
        return obs

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, _ = self.base.reset()
        self.t, self.success = 0, False
        return self._obs(obs), {"success": 0.0}

    def step(self, action):
        a = np.clip(np.asarray(action, np.float64).reshape(ACTION_DIM), -1.0, 1.0)
        obs, reward, _term, trunc, info = self.base.step(a)
        self.t += 1
        step_success = bool(info.get("success", 0.0))
        self.success = self.success or step_success
        info = dict(info, step_success=float(step_success), success=float(self.success))
        truncated = bool(trunc) or self.t >= self.episode_length
        return self._obs(obs), float(reward), False, truncated, info

    def close(self):
        self.base.close()


class MetaWorldExpert(Demonstrator):
    """The class's scripted demonstrator, shown the true goal in place of the hidden one: ours where
    ``_metaworld_policies.POLICIES`` has one (``source`` "flowdpt"), else Meta-World's (``source`` "metaworld")."""

    def __init__(self, env: MetaWorldTaskEnv):
        import_metaworld()
        from metaworld.policies import ENV_POLICY_MAP
        from ._metaworld_policies import POLICIES
        self.env = env
        if env.env_name in POLICIES:
            self.source = "flowdpt"
            self._act = POLICIES[env.env_name]()
        else:
            self.source = "metaworld"
            self._act = ENV_POLICY_MAP[env.env_name]().get_action

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        full = np.asarray(observation, np.float64).copy()
        full[-3:] = self.env.goal
        with warnings.catch_warnings():  # the shipped policies warn "Constant(s) may be too high" on most steps
            warnings.simplefilter("ignore")
            a = self._act(full)
        return np.clip(np.asarray(a, np.float64), -1.0, 1.0).astype(np.float32)


def goal_index(task: Task, seed: int | None) -> int:
    if task.params.get("goal_index") is not None:
        return int(task.params["goal_index"]) % N_GOALS
    return 0 if seed is None else int(seed) % N_GOALS


def _make_env(task: Task, seed: int | None) -> gym.Env:
    p = task.params
    vecs = goals(p["goal_set"], p["env_name"])
    return MetaWorldTaskEnv(p["env_name"], vecs[goal_index(task, seed)], episode_length=task.episode_length,
                            hide_goal=p.get("hide_goal", True))


def _make_demonstrator(task: Task, env: gym.Env) -> MetaWorldExpert:
    return MetaWorldExpert(env.unwrapped)


# ---------------------------------------------------------------------------------------------- catalog
def _tasks() -> tuple[list[Task], list[Task]]:
    scores = package_json(SCORES_FILE).get("tasks", {})  # from scripts/score_table.py --suite metaworld --write
    main, ml1 = [], []
    for c in CLASSES:
        v3 = f"{c}-v3"
        for domain in (DOMAIN, ML1_DOMAIN):
            if domain == ML1_DOMAIN and c in ML45_TEST:
                continue
            name = f"{domain}/{v3}"
            s = scores.get(name, {})
            task = Task(
                name=name, domain=domain, group="metaworld",
                split="test" if (domain == ML1_DOMAIN or c in ML45_TEST) else "train", obs_dim=OBS_DIM,
                action_dim=ACTION_DIM, episode_length=EPISODE_LENGTH, reward_scale=1.0, episode_sparsity=2.0,
                random_score=s.get("random_score"), demonstrator_score=s.get("demonstrator_score"),
                params={"env_name": v3, "goal_set": "ml45" if domain == DOMAIN else "ml1-test",
                        "goal_index": None, "hide_goal": True, "suite": f"metaworld=={SUITE_VERSION}",
                        "demonstrator_success": s.get("demonstrator_success"),
                        "random_success": s.get("random_success")},
                aliases=(v3, f"{c}-v2", f"{DOMAIN}/{c}-v2") if domain == DOMAIN else ())
            (main if domain == DOMAIN else ml1).append(task)
    return main, ml1


def _supersede(tasks: list[Task]) -> list[Task]:
    """Unregister the rows whose full name is now an alias of a new task (the authors' ``metaworld/<c>-v2``), carrying
    their ``reference`` over: ``register_family(replace=True)`` only replaces rows of the *same* name."""
    out = []
    for t in tasks:
        for a in t.aliases:
            old = registry.reference_task(a)
            if old is None or old.name == t.name:
                continue
            registry.unregister([a])
            if t.reference is None and old.reference is not None:
                t = t.replace(reference=old.reference)
        out.append(t)
    return out


def _register_all() -> None:
    main, ml1 = _tasks()
    main = _supersede(main)  # reference_task loads the authors' rows first, so they exist to be taken over
    registry.register_family(DOMAIN, main, _make_env, _make_demonstrator, extra=EXTRA, replace=True)
    registry.register_family(ML1_DOMAIN, ml1, _make_env, _make_demonstrator, extra=EXTRA, replace=True)


_register_all()
