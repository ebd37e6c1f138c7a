"""``citylearn``: CityLearn 2022 challenge districts, one task per 730-hour window, battery control.

As the authors' table: ``2022_phase_{1,2}_task_{00..11}`` simulate time steps [idx*730, idx*730 + 729] of the 2022
phase 1 / phase 2 datasets (5 buildings; idx 0-9 train, 10-11 test) with one central agent (action: the five
batteries' charge, as a fraction of capacity); the reward is minus the cost plus emissions of the electricity
imported. The demonstrator is a receding-horizon LP with perfect foresight of the window's data (``_citylearn_lp``),
re-planned from the env's battery states at every call, so it answers for any visited state. Needs
``citylearn==2.1.2`` (the last release that ships its datasets), with ``--no-deps``: see docs/domains/citylearn.md."""
from __future__ import annotations

import contextlib
import io
import sys
import time

import gymnasium as gym
import numpy as np

from ...errors import FlowDPTError, MissingExtraError
from . import INSTALL_ALL, package_json
from ..base import Demonstrator, Task
from ..registry import register_family

EXTRA = "citylearn"
INSTALL_HINT = f"`{INSTALL_ALL}` (CityLearn alone: pip install 'flowdpt[citylearn]' && pip install --no-deps citylearn==2.1.2)"
DATASETS = {"2022_phase_1": "citylearn_challenge_2022_phase_1", "2022_phase_2": "citylearn_challenge_2022_phase_2"}
WINDOW = 730
N_WINDOWS = 12
TEST_WINDOWS = (10, 11)
OBS_DIM, ACTION_DIM = 60, 5
EPISODE_LENGTH = WINDOW - 1  # CityLearn runs end - start steps in a [start, end] window
LP_HORIZON = 24
LP_ETA = 0.83 ** 0.5  # one-way; CityLearn's efficiency curve runs 0.83-0.9 round trip


def _citylearn_env_class():
    try:
        if "gym" not in sys.modules:
            # gym 0.26.2 (CityLearn 2.1.2's API) prints a deprecation banner on import; keep it off the logs
            with contextlib.redirect_stderr(io.StringIO()):
                import gym  # noqa: F401
        from citylearn.citylearn import CityLearnEnv
    except ImportError as e:
        raise MissingExtraError(
            f"the citylearn tasks need CityLearn 2.1.2, which is not importable here ({e}); install it with "
            f"`{INSTALL_HINT}`") from e
    return CityLearnEnv


class CityLearnWindowEnv(gym.Env):
    """Gymnasium view of one central-agent CityLearn window, with the authors' cost-and-carbon reward."""

    def __init__(self, dataset: str, start: int, end: int, seed: int | None = None):
        cls = _citylearn_env_class()
        self.dataset, self.start, self.end = dataset, int(start), int(end)
        self.cl = cls(DATASETS[dataset], central_agent=True, simulation_start_time_step=self.start,
                      simulation_end_time_step=self.end, random_seed=0 if seed is None else int(seed) % 2**31)
        self.observation_space, self.action_space = (
            gym.spaces.Box(np.asarray(s.low, np.float32), np.asarray(s.high, np.float32), dtype=np.float32)
            for s in (self.cl.observation_space[0], self.cl.action_space[0]))
        self.observation_names = list(self.cl.observation_names[0])
        self._done = True

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)  # the simulation itself is deterministic
        obs = self.cl.reset()
        self._done = False
        return np.asarray(obs[0], np.float32), {"time_step": self.cl.time_step}

    def step(self, action):
        if self._done:
            raise RuntimeError("episode is over: call reset()")
        a = np.clip(np.asarray(action, np.float64).reshape(self.action_space.shape),
                    self.action_space.low, self.action_space.high)
        obs, _, done, _ = self.cl.step([a.tolist()])
        self._done = bool(done)
        return np.asarray(obs[0], np.float32), self.reward_now(), False, self._done, {"time_step": self.cl.time_step}

    def reward_now(self) -> float:
        """sum_b min(-net_b, 0) * price_b + min(-net_b, 0) * carbon_b at the current time step."""
        t = self.cl.time_step
        total = 0.0
        for b in self.cl.buildings:
            imp = min(-float(b.net_electricity_consumption[t]), 0.0)
            total += imp * float(b.pricing.electricity_pricing[t]) + imp * float(b.carbon_intensity.carbon_intensity[t])
        return total


class LPDemonstrator(Demonstrator):
    """Perfect-foresight receding-horizon LP over the window's data; re-plans from the true battery state."""

    def __init__(self, env: CityLearnWindowEnv, horizon: int = LP_HORIZON, eta: float = LP_ETA, backend: str = "auto"):
        from ._citylearn_lp import BatteryLP, BatterySpec
        self.env = env
        base, weight, specs = [], [], []
        for b in env.cl.buildings:
            es = b.energy_simulation
            thermal = np.abs(es.cooling_demand).sum() + np.abs(es.heating_demand).sum() + np.abs(es.dhw_demand).sum()
            if thermal > 0:
                raise FlowDPTError(f"{b.name}: the LP demonstrator models batteries only, but this dataset has "
                                   f"thermal loads")
            base.append(np.asarray(es.non_shiftable_load, np.float64)
                        - np.asarray(b.pv.get_generation(es.solar_generation), np.float64))
            weight.append(np.asarray(b.pricing.electricity_pricing, np.float64)
                          + np.asarray(b.carbon_intensity.carbon_intensity, np.float64))
            bat = b.electrical_storage
            curve = np.asarray(bat.capacity_power_curve, np.float64)  # rows: soc, power fraction
            if curve.shape != (2, 3):
                raise FlowDPTError(f"{b.name}: unexpected capacity-power curve {curve.tolist()}")
            specs.append(BatterySpec(capacity=float(bat.capacity), nominal_power=float(bat.nominal_power), eta=eta,
                                     curve_soc=float(curve[0, 1]), curve_end=float(curve[1, 2])))
        self.H = int(horizon)
        pad = np.zeros((len(base), self.H))
        self.base = np.concatenate([np.stack(base), pad], 1)   # (B, T + H): zero load and
        self.weight = np.concatenate([np.stack(weight), pad], 1)  # zero weight past the window
        self.lp = BatteryLP(specs, self.H, backend=backend)
        self.capacity = np.array([s.capacity for s in specs])
        self.low, self.high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
        self.solves = 0
        self.cpu_seconds = 0.0  # process CPU time spent in LP solves (robust to a loaded machine)

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        cl = self.env.cl
        t = cl.time_step
        bats = [b.electrical_storage for b in cl.buildings]
        e_now = np.array([float(bt.soc[t]) * bt.capacity for bt in bats])
        cap = np.array([float(bt.degraded_capacity) for bt in bats])
        sl = slice(t + 1, t + 1 + self.H)
        c0 = time.process_time()
        energy = self.lp.solve(e_now, self.base[:, sl], self.weight[:, sl], cap)
        self.cpu_seconds += time.process_time() - c0
        self.solves += 1
        return np.clip(energy / self.capacity, self.low, self.high).astype(np.float32)


# ------------------------------------------------------------------------------------------ the task table
def _tasks() -> list[Task]:
    scores = package_json("data/citylearn/scores.json")
    out = []
    for ds in DATASETS:
        for idx in range(N_WINDOWS):
            name = f"{ds}_task_{idx:02d}"
            start, end = idx * WINDOW, idx * WINDOW + WINDOW - 1
            s = scores.get(name, {})
            out.append(Task(
                name=f"citylearn/{name}", domain="citylearn", group=ds,
                split="test" if idx in TEST_WINDOWS else "train", obs_dim=OBS_DIM, action_dim=ACTION_DIM,
                episode_length=EPISODE_LENGTH, reward_scale=_REF_SCALE.get(name, 0.3), episode_sparsity=5.0,
                random_score=s.get("random_score"), demonstrator_score=s.get("demonstrator_score"),
                params={"dataset": ds, "schema": DATASETS[ds], "window": idx, "simulation_start_time_step": start,
                        "simulation_end_time_step": end, "lp_horizon": LP_HORIZON, "lp_eta": LP_ETA},
                aliases=(name,)))
    return out


# the authors' reward_scale per task (REFERENCE.md 4.5), kept so that the shared group heads see the same scale
_REF_SCALE = {f"2022_phase_{p}_task_{i:02d}": v for p, row in (
    (1, (0.25, 0.25, 0.35, 0.35, 0.3, 0.25, 0.3, 0.35, 0.4, 0.35, 0.3, 0.25)),
    (2, (0.25, 0.25, 0.35, 0.35, 0.2, 0.2, 0.25, 0.35, 0.4, 0.35, 0.3, 0.25))) for i, v in enumerate(row)}


def _make_env(task: Task, seed: int | None) -> gym.Env:
    p = task.params
    return CityLearnWindowEnv(p["dataset"], p["simulation_start_time_step"], p["simulation_end_time_step"], seed=seed)


def _make_demonstrator(task: Task, env: gym.Env) -> LPDemonstrator:
    base = env.unwrapped
    if not isinstance(base, CityLearnWindowEnv):
        raise FlowDPTError(f"task {task.name!r}: the LP demonstrator needs a CityLearnWindowEnv, got {type(base)}")
    return LPDemonstrator(base, horizon=task.params.get("lp_horizon", LP_HORIZON),
                          eta=task.params.get("lp_eta", LP_ETA))


# register_family loads the authors' table first, so a direct import of this module replaces its rows too
register_family("citylearn", _tasks(), _make_env, _make_demonstrator, extra=EXTRA, replace=True)
