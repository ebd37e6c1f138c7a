"""A trained demonstrator's deterministic actor, exported as plain arrays and evaluated in numpy, so that collecting
data or scoring a task never needs SB3 or a torch forward pass per step.

npz format: ``n_layers``, ``w{i}``/``b{i}``; ``activation`` (``relu`` | ``tanh``, between layers); ``squash``
(``tanh``: SAC's tanh-Gaussian mean, rescaled to the action box; ``clip``: PPO's Gaussian mean, clipped to it);
``action_low``/``action_high``; optional ``obs_mean``/``obs_var``/``clip_obs`` (VecNormalize statistics) and any
provenance fields (``env_id``, ``algo``, ``trained_steps``, ``seed``, ``eval_return``)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FlowDPTError
from .base import Demonstrator

_ACTIVATIONS = {"relu": lambda h: np.maximum(h, 0.0), "tanh": np.tanh}


class NumpyActor(Demonstrator):
    """observation -> action of an exported actor network (stateless)."""

    def __init__(self, arrays: dict[str, np.ndarray]):
        self.info = {k: (v.item() if np.ndim(v) == 0 else v) for k, v in arrays.items()}
        n = int(arrays["n_layers"])
        self.layers = [(np.asarray(arrays[f"w{i}"], np.float64), np.asarray(arrays[f"b{i}"], np.float64))
                       for i in range(n)]
        self.activation = str(self.info.get("activation", "tanh"))
        self.squash = str(self.info.get("squash", "clip"))
        if self.activation not in _ACTIVATIONS or self.squash not in ("tanh", "clip"):
            raise FlowDPTError(f"unknown actor format: activation {self.activation!r}, squash {self.squash!r}")
        self.low = np.asarray(arrays["action_low"], np.float64)
        self.high = np.asarray(arrays["action_high"], np.float64)
        self.obs_dim = self.layers[0][0].shape[1]
        self.obs_mean = np.asarray(arrays["obs_mean"], np.float64) if "obs_mean" in arrays else None
        self.obs_std = np.sqrt(np.asarray(arrays["obs_var"], np.float64) + 1e-8) if "obs_var" in arrays else None
        self.clip_obs = float(arrays["clip_obs"]) if "clip_obs" in arrays else np.inf

    @classmethod
    def load(cls, path: str | Path | Any) -> "NumpyActor":
        """From a path or an importlib.resources Traversable."""
        try:
            with (path.open("rb") if hasattr(path, "open") and not isinstance(path, (str, Path))
                  else open(path, "rb")) as f:
                return cls(dict(np.load(f, allow_pickle=False)))
        except FileNotFoundError as e:
            raise FlowDPTError(f"no demonstrator weights at {path}") from e
        except ValueError as e:  # an object array: numpy refuses to unpickle it, and so do we
            raise FlowDPTError(f"{path}: demonstrator weights must be plain numeric arrays ({e})") from None

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        h = np.asarray(observation, np.float64).reshape(-1)
        if h.shape[0] != self.obs_dim:
            raise FlowDPTError(f"the actor expects observations of size {self.obs_dim}, got {h.shape[0]}")
        if self.obs_mean is not None:
            h = np.clip((h - self.obs_mean) / self.obs_std, -self.clip_obs, self.clip_obs)
        act = _ACTIVATIONS[self.activation]
        for i, (w, b) in enumerate(self.layers):
            h = w @ h + b
            if i < len(self.layers) - 1:
                h = act(h)
        if self.squash == "tanh":
            return (self.low + 0.5 * (np.tanh(h) + 1.0) * (self.high - self.low)).astype(np.float32)
        return np.clip(h, self.low, self.high).astype(np.float32)
