"""The Industrial Benchmark demonstrator at inference: a small tanh MLP (exported from a Stable-Baselines3
PPO policy by ``scripts/domains2/train_ib.py``) evaluated in numpy, so flowdpt needs no SB3 to run it."""
from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ...errors import FlowDPTError

POLICY_RESOURCE = "data/ib/ppo_policy.npz"


def default_policy_path() -> Any:
    return resources.files("flowdpt.tasks.domains").joinpath(POLICY_RESOURCE)


class MLPPolicy:
    """Deterministic action = clip(mean(features), -1, 1); weights ``w{i}``/``b{i}`` with tanh between."""

    def __init__(self, weights: dict[str, np.ndarray]):
        n = int(weights["n_layers"])
        self.layers = [(np.asarray(weights[f"w{i}"], np.float64), np.asarray(weights[f"b{i}"], np.float64))
                       for i in range(n)]
        self.in_dim = self.layers[0][0].shape[1]
        self.features_version = int(weights.get("features_version", 1))

    @classmethod
    def load(cls, path: str | Path | Any | None = None) -> "MLPPolicy":
        src = default_policy_path() if path is None else path
        try:
            with (src.open("rb") if hasattr(src, "open") and not isinstance(src, (str, Path))
                  else open(src, "rb")) as f:
                data = dict(np.load(f, allow_pickle=False))
        except FileNotFoundError as e:
            raise FlowDPTError(f"the Industrial Benchmark demonstrator weights are missing ({src}); "
                               f"retrain them with `python scripts/domains2/train_ib.py`") from e
        return cls(data)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        h = np.asarray(x, np.float64).reshape(-1)
        if h.shape[0] != self.in_dim:
            raise FlowDPTError(f"IB policy expects {self.in_dim} features, got {h.shape[0]}")
        for i, (w, b) in enumerate(self.layers):
            h = w @ h + b
            if i < len(self.layers) - 1:
                h = np.tanh(h)
        return np.clip(h, -1.0, 1.0).astype(np.float32)
