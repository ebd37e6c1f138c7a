"""Gymnasium adapter for the Industrial Benchmark (``industrial-benchmark-python`` 2.0), driving the simulator class
``IDS`` directly (the package's ``IBGym`` has the old gym API and seeds globally). ``IDS`` draws from numpy's
**global** RNG and calls ``np.random.seed`` when built: each env has its own RandomState, which the simulator
module's ``np.random`` points at during each call into ``IDS``, so numpy's global RNG is never read, seeded or
advanced and interleaved environments are independent and reproducible. ``IDS`` also calls ``np.float``, which
numpy >= 1.24 removed: the module's ``np`` is a proxy that adds it. Both changes stay in that module's namespace."""
from __future__ import annotations

import contextlib
import types
from typing import Any

import gymnasium as gym
import numpy as np

from ...errors import MissingExtraError
from . import INSTALL_ALL

INSTALL_HINT = f"pip install 'flowdpt[ib]' (Industrial Benchmark alone), or `{INSTALL_ALL}` (every suite)"
EPISODE_LENGTH = 250
REWARD_DIVISOR = 100.0
OBS_HIGH = np.array([100, 100, 100, 100, 1000, 1000], np.float32)


class _NumpyProxy(types.ModuleType):
    """Stands in for ``numpy`` in the simulator module: numpy's attributes, ``float`` and a switchable ``random``."""

    float = float  # the alias numpy >= 1.24 removed

    def __init__(self) -> None:
        super().__init__("numpy")
        self.random = np.random  # replaced by an environment's RandomState while it is running

    def __getattr__(self, name: str) -> Any:
        return getattr(np, name)


_IDS_MODULE: Any = None


def ids_module() -> Any:
    """Import the simulator module once and bind its ``np`` to the proxy. Raises MissingExtraError."""
    global _IDS_MODULE
    if _IDS_MODULE is None:
        try:
            import scipy.special  # noqa: F401  (undeclared dependency of the suite)
            from industrial_benchmark_python import IDS as mod
        except ImportError as e:
            raise MissingExtraError(
                f"the industrial_benchmark tasks need the Industrial Benchmark suite, which is not importable "
                f"here ({e}); install it with `{INSTALL_HINT}`") from e
        if not isinstance(mod.np, _NumpyProxy):
            mod.np = _NumpyProxy()
        _IDS_MODULE = mod
    return _IDS_MODULE


class IndustrialBenchmarkEnv(gym.Env):
    """One stationary setpoint. Observation: [setpoint, velocity, gain, shift, fatigue, consumption];
    action: deltas in [-1, 1]^3; reward: -(3 fatigue + consumption) / 100; 250 steps, then truncated."""

    def __init__(self, setpoint: float, *, episode_length: int = EPISODE_LENGTH,
                 reward_divisor: float = REWARD_DIVISOR, seed: int | None = None):
        self._mod = ids_module()
        self.setpoint = float(setpoint)
        self.episode_length = int(episode_length)
        self.reward_divisor = float(reward_divisor)
        self.observation_space = gym.spaces.Box(np.zeros(6, np.float32), OBS_HIGH, dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
        self._rs = np.random.RandomState(0)   # the simulator's private stream (IDS reseeds it per episode)
        self._seeds = np.random.default_rng(seed)  # where the per-episode simulator seeds come from
        self.ids: Any = None
        self.t = 0

    @contextlib.contextmanager
    def _own_rng(self):
        proxy = self._mod.np
        prev, proxy.random = proxy.random, _RandomNamespace(self._rs)
        try:
            yield
        finally:
            proxy.random = prev

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._seeds = np.random.default_rng(seed)
        episode_seed = int(self._seeds.integers(0, 2**31 - 1))
        with self._own_rng():
            self.ids = self._mod.IDS(self.setpoint, stationary_p=True, inital_seed=episode_seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        if self.ids is None:
            raise RuntimeError("call reset() before step()")
        a = np.clip(np.asarray(action, np.float64).reshape(3), -1.0, 1.0)
        with self._own_rng():
            self.ids.step(a)
        self.t += 1
        reward = -float(self.ids.state["cost"]) / self.reward_divisor
        return self._obs(), reward, False, self.t >= self.episode_length, {}

    def _obs(self) -> np.ndarray:
        return np.asarray(self.ids.visibleState()[:-2], np.float32)


class _RandomNamespace:
    """``np.random`` as the simulator sees it: the module-level functions it calls, bound to one
    RandomState; anything else falls through to ``numpy.random`` (constants, classes)."""

    __slots__ = ("_rs",)

    def __init__(self, rs: np.random.RandomState):
        self._rs = rs

    def __getattr__(self, name: str) -> Any:
        return getattr(self._rs if hasattr(self._rs, name) else np.random, name)


def policy_features(ids: Any) -> np.ndarray:
    """The privileged input of the PPO demonstrator (the learner sees only the six visible values): those values,
    the hidden fatigue states, the goldstone (miscalibration) state and the log of the operational-cost buffer,
    scaled to O(1)."""
    s = ids.state
    vis = np.array([s["p"], s["v"], s["g"], s["h"]], np.float64) / 100.0
    fc = np.array([s["f"], s["c"]], np.float64) / 100.0
    hidden = np.array([s["hv"], s["hg"], s["gs_domain"], s["gs_sys_response"], s["gs_phi_idx"] / 12.0,
                       s["he"], s["ge"], s["ve"]], np.float64)
    oc = np.log(np.maximum(np.asarray(s["o"], np.float64), 1e-6)) / 10.0
    return np.concatenate([vis, fc, hidden, oc]).astype(np.float32)


POLICY_FEATURES = 4 + 2 + 8 + 10
