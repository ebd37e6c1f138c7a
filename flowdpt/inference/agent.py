"""``Agent``: a trained FlowDPT acting in environments, online (context grows FIFO from empty) or offline
(a fixed prompt). Every transition is recorded whole: the reward of an episode's last step reaches the
context too, unlike the reference, which drops it at the reset.
"""
from __future__ import annotations

import difflib
from contextlib import nullcontext
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from ..errors import FlowDPTError, UnknownTaskError
from ..training.checkpoint import load_checkpoint


class Agent:
    def __init__(self, model, config: dict[str, Any], metadata: dict[str, dict[str, Any]],
                 device: torch.device, seed: int = 0, steps: int | None = None):
        self.model, self.config, self.metadata, self.device = model.eval(), config, metadata, device
        self.context_len = int(model.cfg.context_len)
        self.steps = steps or model.cfg.flow_steps
        self.seed = seed
        self.task: str | None = None
        self.autocast = (lambda: torch.autocast("cuda", dtype=torch.bfloat16)) if device.type == "cuda" \
            else nullcontext

    @classmethod
    def load(cls, ckpt_dir: str | Path, device: str = "auto", seed: int = 0, steps: int | None = None) -> "Agent":
        dev = torch.device("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else torch.device(device)
        model, config, metadata, _ = load_checkpoint(ckpt_dir, dev)
        return cls(model, config, metadata, dev, seed=seed, steps=steps)

    @property
    def tasks(self) -> list[str]:
        return sorted(self.metadata)

    # ------------------------------------------------------------------------------------------ reset
    def reset(self, task_name: str, prompt: Mapping[str, np.ndarray] | tuple | None = None, num_envs: int = 1,
              seeds: Sequence[int] | None = None) -> None:
        """Start ``num_envs`` fresh contexts for ``task_name``. ``prompt``: None (online), a mapping with
        raw ``observations``, ``actions``, ``rewards`` arrays, or ``(dataset_dir, count)`` for the last
        ``count`` transitions of the task's history there (offline: the context never changes)."""
        if task_name not in self.metadata:
            close = difflib.get_close_matches(task_name, self.tasks, n=3, cutoff=0.4)
            raise UnknownTaskError(f"task {task_name!r} is not in this checkpoint"
                                   + (f"; did you mean {', '.join(map(repr, close))}?" if close else
                                      f" (it knows {len(self.tasks)} tasks, e.g. {', '.join(self.tasks[:3])})"))
        m = self.metadata[task_name]
        self.task, self.group, self.num_envs = task_name, m["group_name"], int(num_envs)
        self.obs_dim, self.act_dim = int(m["observation_shape"]["proprio"][0]), int(m["action_dim"])
        self.obs_mean = np.asarray(m["obs_mean"], np.float32)
        self.obs_std = np.asarray(m["obs_std"], np.float32) + np.float32(1e-6)
        self.reward_scale = float(m.get("reward_scale", 1.0))
        E, L = self.num_envs, self.context_len
        self.ctx_obs = np.zeros((E, L, self.obs_dim), np.float32)
        self.ctx_act = np.zeros((E, L, self.act_dim), np.float32)
        self.ctx_rew = np.zeros((E, L), np.float32)
        self.ctx_len = np.zeros(E, np.int64)
        self.offline = prompt is not None
        if prompt is not None:
            p = self._prompt(prompt)
            n = min(len(p["rewards"]), L)
            self.ctx_obs[:, :n] = self._norm(p["observations"][-n:])
            self.ctx_act[:, :n] = p["actions"][-n:]
            self.ctx_rew[:, :n] = p["rewards"][-n:] * self.reward_scale
            self.ctx_len[:] = n
        seeds = list(seeds) if seeds is not None else [self.seed * 100_003 + i for i in range(E)]
        if len(seeds) != E:
            raise ValueError(f"seeds has {len(seeds)} entries for num_envs={E}")
        self.generators = [torch.Generator().manual_seed(int(s)) for s in seeds]
        self._pending: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def _prompt(self, prompt) -> dict[str, np.ndarray]:
        if isinstance(prompt, tuple):
            from ..data.prompts import prompt_from_dataset
            root, count = prompt
            return prompt_from_dataset(root, self.task, int(count))
        p = {k: np.asarray(prompt[k], np.float32) for k in ("observations", "actions", "rewards")}
        p["rewards"] = p["rewards"].reshape(-1)
        n = len(p["rewards"])
        if p["observations"].shape != (n, self.obs_dim) or p["actions"].shape != (n, self.act_dim):
            raise ValueError(f"prompt for {self.task!r}: expected observations ({n}, {self.obs_dim}) and actions "
                             f"({n}, {self.act_dim}), got {p['observations'].shape} and {p['actions'].shape}")
        for k, v in p.items():
            if not np.all(np.isfinite(v)):
                raise ValueError(f"prompt for {self.task!r}: {k} holds NaN or inf")
        return p

    def _norm(self, obs: np.ndarray) -> np.ndarray:
        return ((obs - self.obs_mean) / self.obs_std).astype(np.float32)

    # -------------------------------------------------------------------------------------------- act
    def act(self, observations: np.ndarray, active: np.ndarray | None = None) -> np.ndarray:
        """Actions for the current observations, shape (num_envs, act_dim), or (act_dim,) for one 1-D
        observation. ``active`` (bool, num_envs) limits the step to some envs; the others keep their
        context unchanged and get NaN actions."""
        if self.task is None:
            raise FlowDPTError("call agent.reset(task_name) before agent.act")
        obs = np.asarray(observations, np.float32)
        single = obs.ndim == 1
        obs = obs.reshape(1, -1) if single else obs
        if obs.shape != (self.num_envs, self.obs_dim):
            raise ValueError(f"task {self.task!r} expects observations of shape ({self.num_envs}, {self.obs_dim})"
                             f"{' or (' + str(self.obs_dim) + ',)' if self.num_envs == 1 else ''}, got "
                             f"{np.asarray(observations).shape}")
        if not np.all(np.isfinite(obs)):
            bad = sorted(set(np.argwhere(~np.isfinite(obs))[:, 0].tolist()))
            raise ValueError(f"observation for env(s) {bad} of task {self.task!r} holds NaN or inf")
        act_mask = np.ones(self.num_envs, bool) if active is None else np.asarray(active, bool)
        rows = np.flatnonzero(act_mask)
        qn = self._norm(obs)
        out = np.full((self.num_envs, self.act_dim), np.nan, np.float32)
        if len(rows):
            n = int(self.ctx_len[rows].max())
            t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).to(self.device)  # noqa: E731
            noise = torch.stack([torch.randn(self.act_dim, generator=self.generators[i]) for i in rows]).to(self.device)
            with torch.no_grad(), self.autocast():
                a = self.model.act(self.group, t(qn[rows]), t(self.ctx_obs[rows, :n]), t(self.ctx_act[rows, :n]),
                                   t(self.ctx_rew[rows, :n]), ctx_len=t(self.ctx_len[rows]), noise=noise,
                                   steps=self.steps)
            out[rows] = a.float().cpu().numpy()
        self._pending = (qn, out, act_mask)
        return out[0] if single else out

    def observe(self, rewards, dones=None) -> None:
        """Record the transition (observation, action, reward) of the last ``act`` for each active env.
        ``dones`` is accepted for the gym loop's convenience: in-context RL keeps the context across
        episodes, so an episode end changes nothing here."""
        if self._pending is None:
            raise FlowDPTError("agent.observe must follow agent.act")
        qn, a, mask = self._pending
        self._pending = None
        r = np.asarray(rewards, np.float32).reshape(-1)
        if r.shape[0] != self.num_envs:
            raise ValueError(f"expected {self.num_envs} rewards, got {r.shape[0]}")
        if self.offline:
            return
        L = self.context_len
        for i in np.flatnonzero(mask):
            n = int(self.ctx_len[i])
            if n == L:  # FIFO: drop the oldest transition
                self.ctx_obs[i, :-1] = self.ctx_obs[i, 1:]
                self.ctx_act[i, :-1] = self.ctx_act[i, 1:]
                self.ctx_rew[i, :-1] = self.ctx_rew[i, 1:]
                n -= 1
            self.ctx_obs[i, n], self.ctx_act[i, n], self.ctx_rew[i, n] = qn[i], a[i], r[i] * self.reward_scale
            self.ctx_len[i] = n + 1

    def context(self, env: int = 0) -> dict[str, np.ndarray]:
        """The current context of one env (normalised observations, raw actions, scaled rewards)."""
        n = int(self.ctx_len[env])
        return {"observations": self.ctx_obs[env, :n].copy(), "actions": self.ctx_act[env, :n].copy(),
                "rewards": self.ctx_rew[env, :n].copy()}
