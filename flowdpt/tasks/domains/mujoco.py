"""MuJoCo locomotion (``gymnasium[mujoco]``): the authors' 11 v4 tasks, their v5 versions, and the paper's
held-out physics variants.

v4 is the default: the authors' data and checkpoint use it, and its observation sizes differ from v5 for Ant,
Humanoid(Standup), Reacher and InvertedDoublePendulum. Pusher-v4 does not run with mujoco >= 3 (which Meta-World
pins): its row stays, and making it raises. Test variants (paper appendix C.1: viscosity 0.05 and 0.1, gravity x1.1
and x0.9) are written into ``model.opt`` once after ``make`` (reset does not reload the model). Demonstrators are
trained v4 actors (``data/mujoco/<Env>-v4.npz``), which the variants and v5 tasks share (through the v4 view of
the state where the layout changed)."""
from __future__ import annotations

import warnings
from importlib import resources
from typing import Any

import gymnasium as gym
import numpy as np

from ...errors import FlowDPTError, MissingExtraError
from . import package_json
from ..base import Task
from .. import registry

DOMAIN = "mujoco"
EXTRA = "mujoco"
INSTALL_HINT = "pip install 'flowdpt[mujoco]'"
# env -> (v4 obs, v5 obs, action dim, episode length); v4 dims are the authors', checked by the tests
ENVS: dict[str, tuple[int, int, int, int]] = {
    "Ant": (27, 105, 8, 1000), "HalfCheetah": (17, 17, 6, 1000), "Hopper": (11, 11, 3, 1000),
    "Humanoid": (376, 348, 17, 1000), "HumanoidStandup": (376, 348, 17, 1000),
    "InvertedDoublePendulum": (11, 9, 1, 1000), "InvertedPendulum": (4, 4, 1, 1000),
    "Pusher": (23, 23, 7, 100), "Reacher": (11, 10, 2, 50), "Swimmer": (8, 8, 2, 1000),
    "Walker2d": (17, 17, 6, 1000),
}
NOT_RUNNABLE = {"Pusher-v4": "Pusher-v4 is only supported on mujoco<3 (gymnasium raises ImportError); "
                             "use mujoco/Pusher-v5"}
VARIANTS: dict[str, dict[str, float]] = {
    "viscosity-0.05": {"viscosity": 0.05}, "viscosity-0.1": {"viscosity": 0.1},
    "gravity-1.1x": {"gravity_scale": 1.1}, "gravity-0.9x": {"gravity_scale": 0.9},
}
# Variants that would not change anything, measured (tests/domains/test_mujoco.py checks the rest do): Swimmer's
# own XML sets viscosity 0.1 already; Swimmer and Reacher move in the horizontal plane, so gravity does nothing;
# Pusher's model has gravity 0.
NO_OP_VARIANTS: dict[str, set[str]] = {"Swimmer": {"viscosity-0.1", "gravity-1.1x", "gravity-0.9x"},
                                       "Reacher": {"gravity-1.1x", "gravity-0.9x"},
                                       "Pusher": {"gravity-1.1x", "gravity-0.9x"}}
SCORES_FILE = "data/mujoco/scores.json"
WEIGHTS_DIR = "data/mujoco"


def _import_mujoco(task: Task) -> None:
    try:
        import mujoco  # noqa: F401
    except ImportError as e:
        raise MissingExtraError(f"task {task.name!r} needs the mujoco package ({e}); install it with "
                                f"{INSTALL_HINT}") from e


def apply_physics(env: gym.Env, viscosity: float | None = None, gravity_scale: float | None = None) -> gym.Env:
    """Change the simulator's physics in place (``model.opt``); the change survives ``reset``."""
    opt = env.unwrapped.model.opt
    if viscosity is not None:
        opt.viscosity = float(viscosity)
    if gravity_scale is not None:
        opt.gravity[:] = np.asarray(opt.gravity) * float(gravity_scale)
    return env


def _make_env(task: Task, seed: int | None) -> gym.Env:
    env_id = task.params["env_id"]
    if env_id in NOT_RUNNABLE:
        raise FlowDPTError(f"task {task.name!r}: {NOT_RUNNABLE[env_id]}")
    _import_mujoco(task)
    with warnings.catch_warnings():  # v4 is our deliberate default: gymnasium's "out of date" warning is noise
        warnings.filterwarnings("ignore", message=r".*is out of date.*")
        env = gym.make(env_id)
    apply_physics(env, **task.params.get("physics", {}))
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env


def actor_resource(env_id: str) -> Any:
    return resources.files("flowdpt.tasks.domains").joinpath(f"{WEIGHTS_DIR}/{env_id}.npz")


def v4_observation(base: str, data: Any) -> np.ndarray:
    """The v4 observation of a simulator state. v4 and v5 share each env's model and differ only in what the
    observation shows, so this lets a v4 actor drive the v5 tasks whose layout changed (checked by the tests
    against gymnasium's own v4 envs)."""
    qpos, qvel = np.asarray(data.qpos), np.asarray(data.qvel)
    if base == "Reacher":
        theta = qpos[:2]
        tip_to_target = data.body("fingertip").xpos - data.body("target").xpos
        parts = [np.cos(theta), np.sin(theta), qpos[2:], qvel[:2], tip_to_target]
    elif base == "InvertedDoublePendulum":
        parts = [qpos[:1], np.sin(qpos[1:]), np.cos(qpos[1:]), np.clip(qvel, -10, 10),
                 np.clip(data.qfrc_constraint, -10, 10)]
    elif base == "Ant":  # v4's default leaves the contact forces out
        parts = [qpos[2:], qvel]
    elif base in ("Humanoid", "HumanoidStandup"):
        parts = [qpos[2:], qvel, data.cinert.flat, data.cvel.flat, data.qfrc_actuator.flat, data.cfrc_ext.flat]
    else:
        raise FlowDPTError(f"{base}: v4 and v5 observations already agree")
    return np.concatenate([np.ravel(p) for p in parts]).astype(np.float64)


class V4View:
    """A v4 actor acting in a v5 env with another observation layout: it reads the state from the env."""

    def __init__(self, actor: Any, env: gym.Env, base: str):
        self.actor, self.env, self.base = actor, env, base

    def reset(self) -> None:
        self.actor.reset()

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        return self.actor(v4_observation(self.base, self.env.unwrapped.data))


def _make_demonstrator(task: Task, env: gym.Env):
    from ..actor import NumpyActor
    env_id = task.params["env_id"]
    base, version = env_id.rsplit("-v", 1)
    same_layout = ENVS[base][0] == ENVS[base][1]
    candidates = [env_id] + ([f"{base}-v4"] if version != "4" else [])
    for c in candidates:
        res = actor_resource(c)
        if res.is_file():
            actor = NumpyActor.load(res)  # a v4 actor for another layout gets the v4 view of the v5 state
            return actor if c == env_id or same_layout else V4View(actor, env, base)
    raise FlowDPTError(f"task {task.name!r}: no demonstrator is shipped for {env_id}; train one with "
                       f"`flowdpt demonstrators train --env {candidates[-1]}` and put the .npz in "
                       f"flowdpt/tasks/domains/{WEIGHTS_DIR}/")


def measured_scores() -> dict[str, dict[str, Any]]:
    return package_json(SCORES_FILE)


def _tasks() -> list[Task]:
    scores = measured_scores()
    out = []
    for env, (obs4, obs5, act, length) in ENVS.items():
        ref = registry.reference_task(f"{DOMAIN}/{env}-v4")
        rs = ref.reward_scale if ref else 0.1
        sparsity = ref.episode_sparsity if ref else 5.0
        for version, obs in (("4", obs4), ("5", obs5)):
            env_id = f"{env}-v{version}"
            group = f"{env.lower()}_v{version}"
            rows = [(env_id, "train", {})]
            if env_id not in NOT_RUNNABLE and (version == "4" or env_id == "Pusher-v5"):
                rows += [(f"{env_id}-{k}", "test", v) for k, v in VARIANTS.items()
                         if k not in NO_OP_VARIANTS.get(env, ())]
            for name, split, physics in rows:
                s = scores.get(f"{DOMAIN}/{name}", {})
                out.append(Task(
                    name=f"{DOMAIN}/{name}", domain=DOMAIN, group=group, split=split, obs_dim=obs, action_dim=act,
                    episode_length=length, reward_scale=rs, episode_sparsity=sparsity,
                    random_score=s.get("random_score"), demonstrator_score=s.get("demonstrator_score"),
                    params={"env_id": env_id, "physics": physics,
                            **({"unavailable": NOT_RUNNABLE[env_id]} if env_id in NOT_RUNNABLE else {})},
                    aliases=(name,)))
    return out


# _tasks' reference_task loads the authors' rows first, so their reference values carry over
registry.register_family(DOMAIN, _tasks(), _make_env, _make_demonstrator, extra=EXTRA, replace=True)
