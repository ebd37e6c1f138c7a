"""The Industrial Benchmark demonstrator at inference: a small tanh MLP (exported from a Stable-Baselines3
PPO policy by ``scripts/train_ib_demonstrator.py``) evaluated in numpy, so flowdpt needs no SB3 to run it."""
from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..actor import NumpyActor
from ...errors import FlowDPTError

POLICY_RESOURCE = "data/ib/ppo_policy.npz"


def default_policy_path() -> Any:
    return resources.files("flowdpt.tasks.domains").joinpath(POLICY_RESOURCE)


class MLPPolicy(NumpyActor):
    """A NumpyActor in the IB file's layout: tanh between layers, the mean clipped to [-1, 1]."""

    def __init__(self, weights: dict[str, np.ndarray]):
        out = np.asarray(weights[f"w{int(weights['n_layers']) - 1}"]).shape[0]
        super().__init__({"activation": np.array("tanh"), "squash": np.array("clip"),
                          "action_low": -np.ones(out), "action_high": np.ones(out), **weights})

    @classmethod
    def load(cls, path: str | Path | Any | None = None) -> "MLPPolicy":
        src = default_policy_path() if path is None else path
        try:
            return super().load(src)
        except FlowDPTError as e:
            raise FlowDPTError(f"the Industrial Benchmark demonstrator weights are missing ({src}); "
                               f"retrain them with `python scripts/train_ib_demonstrator.py`") from e
