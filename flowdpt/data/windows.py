"""The AD sampler (``layout: ad``): windows of ``context_len + 1`` transitions gathered by the DPT sampler's rules
(``DPTDataset.window``), never permuted; the last ``context_len`` are the tokens, each carrying the previous
step's action and reward. Targets are the actions the history took (noise and all), never
``demonstrator_action``: AD distils the learning algorithm, not the expert."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from ..errors import ConfigError
from .format import ACT_KEY, OBS_KEY, REW_KEY
from .sampler import DPTDataset, GroupRows, range_steps, stack_by_group

WINDOW_KEYS = ("observations", "prev_actions", "prev_rewards", "episode_start", "target_actions")


class ADDataset(DPTDataset):
    """AD windows from a dataset directory, with ``DPTDataset``'s options (but the query ones) and seeding."""

    def __init__(self, root: str | Path, context_len: int = 256, tasks: str | Sequence[str] | None = None, **kw: Any):
        for k in ("independent_query", "context_query", "nearest_windows", "queries", "permute"):
            if k in kw:
                raise ConfigError(f"ADDataset has no {k!r}: an AD window is one chronological stream, with no "
                                  f"query and no permutation")
        super().__init__(root, context_len, tasks, permute=False, **kw)

    def sample(self, ti: int, rng: np.random.Generator) -> dict[str, Any]:
        """One window of task index ``ti``: arrays of ``context_len`` tokens (see the module docstring)."""
        t, fi, reader, ranges = self.window(ti, rng)
        steps = range_steps(ranges)
        obs, act = reader.read(OBS_KEY, ranges), reader.read(ACT_KEY, ranges)
        rew = reader.read(REW_KEY, ranges).reshape(-1) * t.reward_scale
        mean, std = self.norm[t.name]
        return {"task": t.name, "group": t.group, "steps": steps[1:],
                "observations": ((obs[1:] - mean) / std).astype(np.float32),
                "prev_actions": act[:-1].astype(np.float32), "prev_rewards": rew[:-1].astype(np.float32),
                # step_num == 0 (the catalog's episode starts); a window's later pieces all begin at one
                "episode_start": np.isin(steps, fi.ep_starts)[1:], "target_actions": act[1:].astype(np.float32)}


@dataclass
class WindowBatch(GroupRows):
    """All windows of one task group in a batch, stacked so that the group's encoders and head run once."""
    group: str
    tasks: list[str]
    observations: torch.Tensor    # (B, T, obs_dim), normalised
    prev_actions: torch.Tensor    # (B, T, act_dim): the action of the step before each token's
    prev_rewards: torch.Tensor    # (B, T): the reward of the step before, scaled
    episode_start: torch.Tensor   # (B, T) bool: the token's step is an episode's first (step_num == 0)
    target_actions: torch.Tensor  # (B, T, act_dim): the action the history took at the token's step


def collate_windows(items: list[dict[str, Any]]) -> list[WindowBatch]:
    """Stack windows per group (see ``stack_by_group``)."""
    return [WindowBatch(g, tasks, *ts) for g, tasks, ts in stack_by_group(items, WINDOW_KEYS)]
