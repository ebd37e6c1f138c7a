"""``metadrive``: the authors' 21 MetaDrive driving tasks (REFERENCE 4.9), headless and offline.

Each task is a procedurally generated 3-lane road without traffic (blocks: S straight, C curve, O roundabout, T
T-intersection); ``cones_*`` put an accident scene on every straight/curve block. Observation: the lidar-state
vector (275 numbers) with the authors' correction ``obs[i] -> 1 - obs[i]`` (i = 10, 15); action: [steering,
throttle/brake]. One fixed map per task with stock MetaDrive 0.4.3 (the authors patched it to seed the map
separately): ``start_seed=map_seed, num_scenarios=1``, so every reset rebuilds the map and the accident scene from
the task's map seed, while the spawn lane, as in the paper, is drawn from the ``reset(seed=...)`` generator.
Demonstrators (per task, by measurement: MetaDrive's PPO expert, its IDM, or our ``route``) are only *asked* for the
action: the action passed to ``step`` is the one driven. MetaDrive is imported only in the env factory, with its
asset download (needless headless) made an error. See docs/domains/metadrive.md."""
from __future__ import annotations

import math
import os
import warnings
import weakref
from typing import Any

import gymnasium as gym
import numpy as np

from ...errors import FlowDPTError, MissingExtraError
from . import package_json
from ..base import Demonstrator, Task
from .. import registry

DOMAIN = "metadrive"
EXTRA = "metadrive"
VERSION = "0.4.3"
INSTALL_HINT = f"pip install 'flowdpt[metadrive]' (metadrive-simulator=={VERSION}, Python < 3.12)"
GROUP = "def_default"
EPISODE_LENGTH = 1000
LANE_NUM = 3
OBS_DIM, ACTION_DIM = 275, 2  # 19 ego/navigation + 4 * 4 nearest vehicles + 240 lidar
LIDAR = {"num_lasers": 240, "distance": 50, "num_others": 4, "gaussian_noise": 0.0, "dropout_prob": 0.0}
CORRECTED = (10, 15)  # observation entries the authors flip (x -> 1 - x), as MetaDrive's expert does
SCORES_FILE = "data/metadrive/scores.json"

# task -> (block string, map seed, accident_prob, demonstrator). The authors' def_S / cones_S have no map seed
# (their map followed the episode seed); we fix scenario 0. cones_C_520 really has 4 curve blocks (the authors'
# config), unlike def_C_520. Demonstrators: measured by scripts/score_table.py --suite metadrive (DEMONSTRATOR_WHY).
TASKS: dict[str, tuple[str, int, float, str]] = {
    "def_S": ("SSSSSS", 0, 0.0, "expert"),
    "def_C_69": ("CCCCC", 69, 0.0, "expert"),
    "def_C_859": ("CCCCC", 859, 0.0, "expert"),
    "def_C_574": ("CCCCC", 574, 0.0, "expert"),
    "def_C_85": ("CCCCC", 85, 0.0, "expert"),
    "def_C_785": ("CCCCC", 785, 0.0, "expert"),
    "def_C_520": ("CCCCC", 520, 0.0, "expert"),
    "def_O_785": ("OOOOO", 785, 0.0, "route"),
    "def_O_291": ("OOOOO", 291, 0.0, "route"),
    "def_O_647": ("OOOOO", 647, 0.0, "route"),
    "def_O_971": ("OOOOO", 971, 0.0, "route"),
    "def_T_971": ("TTTTTT", 971, 0.0, "expert"),
    "def_T_855": ("TTTTTT", 855, 0.0, "expert"),
    "def_T_98": ("TTTTTT", 98, 0.0, "expert"),
    "cones_S": ("SSSSSS", 0, 1.0, "idm"),
    "cones_C_69": ("CCCCC", 69, 1.0, "idm"),
    "cones_C_859": ("CCCCC", 859, 1.0, "idm"),
    "cones_C_574": ("CCCCC", 574, 1.0, "idm"),
    "cones_C_85": ("CCCCC", 85, 1.0, "idm"),
    "cones_C_785": ("CCCCC", 785, 1.0, "idm"),
    "cones_C_520": ("CCCC", 520, 1.0, "idm"),
}
TEST_TASKS = frozenset({"def_C_574", "def_O_785", "def_T_971", "cones_C_69"})  # the authors' split
DEMONSTRATORS = ("expert", "idm", "route")
DEMONSTRATOR_WHY = {  # stored in each task's params: why its demonstrator (measured, docs/domains/metadrive.md)
    "expert": "PPO expert: arrives in 100 % of 10 episodes; IDM not better",
    "idm": "IDM: arrives in 100 % of 10 episodes around the accident scenes; the PPO expert 0-40 %",
    "route": "route lane keeping: the PPO expert arrives only from spawn lanes 0 and 1 (50 %), IDM 0 %",
}


# ------------------------------------------------------------------------------------------------ the suite
def _import_metadrive() -> Any:
    """Import MetaDrive with the asset download disabled; returns the MetaDriveEnv class."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # MetaDrive imports pygame, which greets on import
    try:
        with warnings.catch_warnings():  # pygame's own "pkg_resources is deprecated" on import: not ours to fix
            warnings.filterwarnings("ignore", message=r".*pkg_resources is deprecated.*")
            import metadrive.engine.base_engine as base_engine
            from metadrive.envs.metadrive_env import MetaDriveEnv
    except ImportError as e:
        raise MissingExtraError(f"the metadrive tasks need metadrive-simulator=={VERSION}, which is not importable "
                                f"here ({e}); install it with `{INSTALL_HINT}`") from e
    if not getattr(base_engine.BaseEngine.try_pull_asset, "_flowdpt", False):
        def no_asset_check() -> None:
            """Headless MetaDrive loads no model or texture, so the assets are not needed."""

        def no_download(*_a: Any, **_k: Any) -> None:
            raise FlowDPTError(
                "MetaDrive asked to download its assets (assets.zip from GitHub); flowdpt runs MetaDrive headless "
                "(use_render=False, image_observation=False), which needs none, and never downloads them")

        no_asset_check._flowdpt = True  # type: ignore[attr-defined]
        base_engine.BaseEngine.try_pull_asset = staticmethod(no_asset_check)
        base_engine.pull_asset = no_download
    return MetaDriveEnv


_LIVE: "weakref.WeakSet[MetaDriveTaskEnv]" = weakref.WeakSet()


class MetaDriveTaskEnv(gym.Env):
    """One task's fixed map, headless, with the authors' observation correction and a random spawn lane.
    ``info["success"]`` is MetaDrive's ``arrive_dest``. MetaDrive allows one engine per process: a second env while
    one is open raises; ``close()`` the first."""

    def __init__(self, blocks: str, map_seed: int, accident_prob: float, horizon: int = EPISODE_LENGTH,
                 lane_num: int = LANE_NUM, seed: int | None = None):
        cls = _import_metadrive()
        from metadrive.engine.engine_utils import engine_initialized
        if any(not e._closed for e in _LIVE) or engine_initialized():
            raise FlowDPTError("MetaDrive runs one environment per process and one is open already: close() it "
                               "before making another (or run the tasks in separate processes)")
        self.blocks, self.map_seed, self.accident_prob = str(blocks), int(map_seed), float(accident_prob)
        self.lane_num, self.horizon = int(lane_num), int(horizon)
        self.config = {
            "use_render": False, "image_observation": False, "log_level": 50,
            "map_config": {"type": "block_sequence", "config": self.blocks, "lane_num": self.lane_num},
            "start_seed": self.map_seed, "num_scenarios": 1,
            "horizon": self.horizon, "traffic_density": 0.0, "accident_prob": self.accident_prob,
            "random_spawn_lane_index": False,  # we draw the spawn lane ourselves, from reset's seed
            "vehicle_config": {"lidar": dict(LIDAR)},
            # build the vehicle (and every object) anew at each reset: a recycled vehicle keeps some physics
            # state, so an episode differed from the same seed's in a fresh env (1e-9 at its first step, 1e-3
            # after 1000), i.e. it depended on the episodes before it
            "force_destroy": True,
        }
        self.md = cls(self.config)
        self._closed = False
        _LIVE.add(self)
        space = self.md.observation_space
        self.observation_space = gym.spaces.Box(np.asarray(space.low, np.float32), np.asarray(space.high, np.float32),
                                                dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        if self.observation_space.shape != (OBS_DIM,):
            raise FlowDPTError(f"MetaDrive's observation has shape {self.observation_space.shape}, expected "
                               f"({OBS_DIM},): is metadrive-simulator {VERSION} installed?")
        if seed is not None:
            self.action_space.seed(int(seed))
        self.spawn_lane: int | None = None

    @property
    def agent(self) -> Any:
        """The ego vehicle (valid after reset)."""
        return self.md.agent

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.spawn_lane = int(self.np_random.integers(self.lane_num))
        agent_cfg = self.md.config["agent_configs"]["default_agent"]
        road_start, road_end = agent_cfg["spawn_lane_index"][:2]
        agent_cfg["spawn_lane_index"] = (road_start, road_end, self.spawn_lane)
        obs, info = self.md.reset(seed=self.map_seed)  # the task's one scenario: map and accident scene
        return _correct(obs), dict(info, spawn_lane=self.spawn_lane)

    def step(self, action):
        a = np.clip(np.asarray(action, np.float64).reshape(ACTION_DIM), -1.0, 1.0)
        obs, r, term, trunc, info = self.md.step(a)
        info = dict(info, success=bool(info.get("arrive_dest", False)))
        return _correct(obs), float(r), bool(term), bool(trunc), info

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.md.close()


def _correct(obs: np.ndarray) -> np.ndarray:
    """The authors' ObsCorrectionWrapper (and MetaDrive's expert): flip two navigation entries."""
    obs = np.array(obs, np.float32, copy=True)
    obs[list(CORRECTED)] = 1.0 - obs[list(CORRECTED)]
    return obs


def map_signature(env: MetaDriveTaskEnv) -> dict[str, Any]:
    """What makes the map: block types, every lane's end points, the accident objects' positions."""
    engine = env.md.engine
    m = engine.current_map
    lanes = []
    for start, ends in sorted(m.road_network.graph.items()):
        for end, lane_list in sorted(ends.items()):
            for lane in lane_list:
                ends_xy = np.concatenate([lane.position(0, 0), lane.position(lane.length, 0)])
                lanes.append([start, end, *np.round(ends_xy, 3).tolist()])
    objects = sorted([type(o).__name__, *np.round(np.asarray(o.position, np.float64), 3).tolist()]
                     for o in engine.get_objects().values() if o is not env.agent)
    return {"blocks": [type(b).__name__ for b in m.blocks], "lanes": lanes, "objects": objects}


# ------------------------------------------------------------------------------------------ demonstrators
class ExpertDemonstrator(Demonstrator):
    """MetaDrive's PPO expert (``metadrive.examples.expert``), deterministic (its mean action), on the live ego
    vehicle. The expert's throttle can exceed 1 (seen: 1.28); it is clipped into the action box."""

    def __init__(self, env: MetaDriveTaskEnv):
        from metadrive.examples import expert
        self.env, self._expert = env, expert

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        a = self._expert(self.env.agent, deterministic=True)
        return np.clip(np.asarray(a, np.float64), -1.0, 1.0).astype(np.float32)


class IDMDemonstrator:
    """MetaDrive's IDM + lane-change rule policy on the ego vehicle, only asked (``act()``), never registered with
    the engine. It keeps routing and PID state: rebuilt each episode, and asked once per step, in order."""

    def __init__(self, env: MetaDriveTaskEnv, seed: int = 0):
        from metadrive.policy.idm_policy import IDMPolicy
        self.env, self._cls, self.seed = env, IDMPolicy, int(seed)
        self._policy = self._vehicle = None
        self._episode = 0

    def reset(self) -> None:
        self._policy = None
        self._episode += 1

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        agent = self.env.agent
        if self._policy is None or self._vehicle is not agent:
            self._policy = self._cls(agent, random_seed=self.seed + self._episode)
            self._vehicle = agent
        a = self._policy.act(agent.id)
        return np.clip(np.asarray(a, np.float64), -1.0, 1.0).astype(np.float32)


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


class RouteDemonstrator(Demonstrator):
    """Lane keeping along MetaDrive's navigation route, for the roundabouts, where the stock expert leaves the road
    from the outer spawn lane and IDM crosses continuous lines. It follows the centre of the car's route lane (same
    index on every later road: no traffic, no lane changes) with a Stanley-style law (heading error + offset term +
    curvature feed-forward), at a speed that keeps the lateral acceleration of the next 25 m below ``a_lat``.
    Memoryless, so it answers for any state the collection's noisy actions lead to. Gains: a few settings tried on
    def_O_291, one episode per spawn lane (docs/domains/metadrive.md)."""

    def __init__(self, env: MetaDriveTaskEnv, offset_gain: float = 4.0, feed_forward: float = 1.5,
                 a_lat: float = 5.0, v_max_kmh: float = 50.0, speed_gain: float = 0.5, preview: float = 25.0):
        self.env, self.offset_gain, self.feed_forward = env, float(offset_gain), float(feed_forward)
        self.a_lat, self.v_max, self.speed_gain, self.preview = float(a_lat), v_max_kmh / 3.6, speed_gain, preview

    def _route_lanes(self, agent: Any) -> list:
        """The lane the car is on, then the same-index lanes of the rest of the route."""
        nav = agent.navigation
        route, graph = nav.checkpoints, nav.map.road_network.graph
        lane = nav.current_lane
        roads = list(zip(route[:-1], route[1:]))
        if tuple(lane.index[:2]) not in roads:  # off the route: the nearest lane of the current route road
            lane = min(nav.current_ref_lanes, key=lambda l: abs(l.local_coordinates(agent.position)[1]))
        k = roads.index(tuple(lane.index[:2]))
        i = lane.index[2]
        return [lane] + [graph[a][b][min(i, len(graph[a][b]) - 1)] for a, b in roads[k + 1:]]

    @staticmethod
    def _at(lanes: list, s: float) -> tuple[Any, float]:
        """(lane, longitudinal position) ``s`` metres along the chain of lanes."""
        for lane in lanes[:-1]:
            if s <= lane.length:
                return lane, s
            s -= lane.length
        return lanes[-1], min(s, lanes[-1].length)

    @staticmethod
    def _curvature(lane: Any, s: float) -> float:
        """Signed (+ = turning left), from the lane heading 1 m either side."""
        return _wrap(lane.heading_theta_at(min(s + 1.0, lane.length)) - lane.heading_theta_at(max(s - 1.0, 0.0))) / 2

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        agent = self.env.agent
        lanes = self._route_lanes(agent)
        h = float(agent.heading_theta)
        pos = np.asarray(agent.position, np.float64) + self.feed_forward / 2 * np.array([math.cos(h), math.sin(h)])
        while True:  # the lane under the front of the car
            s, _ = lanes[0].local_coordinates(pos)
            if s <= lanes[0].length or len(lanes) == 1:
                break
            lanes = lanes[1:]
        lane = lanes[0]
        centre, lane_h = np.asarray(lane.position(s, 0.0)), lane.heading_theta_at(s)
        left = -math.sin(lane_h) * (pos[0] - centre[0]) + math.cos(lane_h) * (pos[1] - centre[1])
        v = float(agent.speed_km_h) / 3.6
        delta = (_wrap(lane_h - h) + math.atan2(-self.offset_gain * left, v + 1.0)
                 + math.atan(self.feed_forward * self._curvature(*self._at(lanes, s))))
        steer = delta / math.radians(agent.max_steering)  # action 1 = max_steering, + = left
        v_target = self.v_max
        for ahead in np.arange(0.0, self.preview, 2.0):
            k = abs(self._curvature(*self._at(lanes, s + ahead)))
            if k > 1e-4:
                v_target = min(v_target, math.sqrt(self.a_lat / k))
        return np.clip([steer, self.speed_gain * (v_target - v)], -1.0, 1.0).astype(np.float32)


def make_demonstrator(env: MetaDriveTaskEnv, kind: str,
                      seed: int = 0) -> ExpertDemonstrator | IDMDemonstrator | RouteDemonstrator:
    makers = {"expert": ExpertDemonstrator, "idm": lambda e: IDMDemonstrator(e, seed=seed), "route": RouteDemonstrator}
    if kind not in makers:
        raise FlowDPTError(f"unknown MetaDrive demonstrator {kind!r}; expected one of {DEMONSTRATORS}")
    return makers[kind](env)


# ------------------------------------------------------------------------------------------ the task table
def measured_scores() -> dict[str, dict[str, Any]]:
    return package_json(SCORES_FILE)


def _tasks() -> list[Task]:
    scores = measured_scores()
    out = []
    for name, (blocks, map_seed, acc, demo) in TASKS.items():
        ref = registry.reference_task(f"{DOMAIN}/{name}")
        s = scores.get(f"{DOMAIN}/{name}", {})
        out.append(Task(
            name=f"{DOMAIN}/{name}", domain=DOMAIN, group=GROUP, split="test" if name in TEST_TASKS else "train",
            obs_dim=OBS_DIM, action_dim=ACTION_DIM, episode_length=EPISODE_LENGTH,
            reward_scale=ref.reward_scale if ref else 1.0, episode_sparsity=ref.episode_sparsity if ref else 2.0,
            random_score=s.get("random_score"), demonstrator_score=s.get("demonstrator_score"),
            params={"blocks": blocks, "map_seed": map_seed, "accident_prob": acc, "lane_num": LANE_NUM,
                    "traffic_density": 0.0, "horizon": EPISODE_LENGTH, "lidar": dict(LIDAR),
                    "obs_correction": list(CORRECTED), "demonstrator": demo, "demonstrator_why": DEMONSTRATOR_WHY[demo],
                    "env_per_process": True}, aliases=(name,)))
    return out


def _make_env(task: Task, seed: int | None) -> MetaDriveTaskEnv:
    p = task.params
    return MetaDriveTaskEnv(p["blocks"], p["map_seed"], p["accident_prob"], horizon=p["horizon"],
                            lane_num=p["lane_num"], seed=seed)


def _make_demonstrator(task: Task, env: gym.Env):
    base = env.unwrapped
    if not isinstance(base, MetaDriveTaskEnv):
        raise FlowDPTError(f"task {task.name!r}: the MetaDrive demonstrators need a MetaDriveTaskEnv, got {type(base)}")
    return make_demonstrator(base, task.params["demonstrator"], seed=task.params["map_seed"])


# _tasks' reference_task loads the authors' rows first, so their reference values carry over
registry.register_family(DOMAIN, _tasks(), _make_env, _make_demonstrator, extra=EXTRA, replace=True)
