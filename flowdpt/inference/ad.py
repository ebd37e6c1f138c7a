"""``ADStream``: what an ``Agent`` delegates to for an AD checkpoint (``layout: ad``, model/ad.py).

Each env row is one chronological stream kept as the model's KV cache: an online step costs one token per
block over at most ``context_len`` kept tokens, whatever the step count. ``act`` builds the step's token
(the observation, the previous action and reward, or the padding at an episode's first step), attends with it
and holds its keys and values; ``observe`` writes them and notes the action, reward and whether the episode
ended. So acting twice before observing (resampling one state, as the belief analysis does) changes nothing.

Offline, the prompt is encoded once as a chronological prefix and, as in Vintix I (REFERENCE.md §5.3), the
agent's own transitions are then appended after it, sliding the prompt out of the window as they come: an AD
model has no query slot that could act from a fixed context, only a stream to continue. An offline job with an
empty prompt is therefore the online one. The prompt's first token, whose previous step is unknown, and any
token whose ``step_nums`` entry is 0 get the padding; a prompt without ``step_nums`` has no episode starts
but its first. After a reset or a prompt the env starts an episode, so the first own token is padded too.
"""
from __future__ import annotations

import numpy as np
import torch


class ADStream:
    def __init__(self, model, group: str, rows: int, act_dim: int, device: torch.device, dtype: torch.dtype):
        self.model, self.group, self.device = model, group, device
        self.cache = model.new_cache(rows, device, dtype)
        self.prev_act = np.zeros((rows, act_dim), np.float32)
        self.prev_rew = np.zeros(rows, np.float32)
        self.start = np.ones(rows, bool)  # the next token is an episode's first
        self._pending = None

    def _t(self, a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a)).to(self.device)

    def prompt(self, rows: np.ndarray, obs: np.ndarray, act: np.ndarray, rew: np.ndarray,
               starts: np.ndarray) -> None:
        """Encode prompts of one length n for ``rows``: normalised obs (R, n, o), actions (R, n, a), scaled
        rewards (R, n), episode starts (R, n) (the first always counts as one)."""
        prev_act = np.concatenate([np.zeros_like(act[:, :1]), act[:, :-1]], axis=1)
        prev_rew = np.concatenate([np.zeros_like(rew[:, :1]), rew[:, :-1]], axis=1)
        starts = starts.copy()
        starts[:, 0] = True
        t = self._t
        self.model.append(self.cache, self.group, t(rows), t(obs), t(prev_act), t(prev_rew), t(starts))

    def act(self, rows: np.ndarray, obs: np.ndarray, noise: torch.Tensor, steps: int) -> torch.Tensor:
        """Actions (R, a) for the env rows ``rows`` at normalised observations (R, o)."""
        every = len(rows) == len(self.start)
        t = self._t
        a, self._pending = self.model.act_cached(self.group, self.cache, None if every else t(rows), t(obs),
                                                 t(self.prev_act[rows]), t(self.prev_rew[rows]),
                                                 t(self.start[rows]), noise=noise, steps=steps)
        return a

    def observe(self, mask: np.ndarray, actions: np.ndarray, rewards: np.ndarray, dones: np.ndarray) -> None:
        """Write the acted tokens of the rows in ``mask`` and note their action, scaled reward and episode end."""
        if self._pending is not None and mask.any():
            self.model.commit(self.cache, self._pending)
        self._pending = None
        self.prev_act[mask], self.prev_rew[mask], self.start[mask] = actions[mask], rewards[mask], dones[mask]
