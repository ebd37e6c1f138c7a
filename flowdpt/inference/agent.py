"""``Agent``: a trained FlowDPT acting in environments, online (context grows FIFO from empty) or offline
(a fixed prompt). Every transition is recorded whole: an episode's last reward reaches the context too, unlike
the reference, which drops it at the reset. What a layout keeps between actions (cached keys and values, AD's
stream) is its ``model.new_state``; the agent keeps the prompt pool and the FIFO context and calls that state."""
from __future__ import annotations

import difflib
from contextlib import nullcontext
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from ..errors import ConfigError, FlowDPTError, UnknownTaskError
from ..model.flowdpt import ContextState
from ..training.checkpoint import META_FILE, check_metadata, load_checkpoint


def _unknown(kind: str, name: str, known: list[str]) -> UnknownTaskError:
    """The error for a task or group name the checkpoint lacks, with the closest names it has."""
    close = difflib.get_close_matches(name, known, n=3, cutoff=0.4)
    return UnknownTaskError(f"{kind} {name!r} is not in this checkpoint"
                            + (f"; did you mean {', '.join(map(repr, close))}?" if close else
                               f" (it knows {len(known)} {kind}s, e.g. {', '.join(known[:3])})"))


def square_distances(obs: np.ndarray, length: np.ndarray, query: np.ndarray) -> np.ndarray:
    """(R, P) squared Euclidean distances from each row's query to its first ``length[i]`` observations, inf
    past them. Shapes (R, P, d), (R,), (R, d)."""
    sq = ((obs - query[:, None]) ** 2).sum(-1)
    sq[np.arange(obs.shape[1])[None] >= length[:, None]] = np.inf
    return sq


def nearest_context(sq: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each row of ``square_distances`` (at least one finite): the index of the nearest observation, its
    distance, and the distance to the farthest one."""
    j = sq.argmin(1)
    far = np.where(np.isfinite(sq), sq, -np.inf).max(1)
    return j, np.sqrt(sq[np.arange(len(sq)), j]), np.sqrt(far)


PROMPT_SELECTS = ("auto", "last", "nearest")


def trained_nearest(config: Mapping[str, Any], domain: str | None) -> bool:
    """Whether a checkpoint's training gave tasks of ``domain`` retrieved contexts (``data.nearest_windows``
    and ``data.nearest_domains``)."""
    data = config.get("data") or {}
    chosen = data.get("nearest_domains")
    return bool(data.get("nearest_windows")) and (chosen is None or domain in chosen)


def nearest_groups(config: Mapping[str, Any], metadata: Mapping[str, Mapping[str, Any]]) -> set[str]:
    """The groups with a training task that had retrieved contexts (``prompt_select="auto"`` reads the nearest
    there). By group, as the encoders and head are: Meta-World's ML1 goals have no training task, ML45 has."""
    return {m["group_name"] for m in metadata.values()
            if m.get("split") == "train" and trained_nearest(config, m.get("domain"))}


class Agent:
    """A checkpoint acting. ``retrieval_lambda`` > 0 mixes in the action of the prompt state nearest the query,
    as REGENT does (Sridhar et al. 2024): ``w * a_nearest + (1 - w) * a_model``, ``w = exp(-lambda * d / d_max)``,
    d and d_max the nearest and farthest prompt states' distances (normalised observations). An offline prompt is
    kept whole (the pool the retrieval searches); of one longer than the context the model sees (``prompt_select``)
    its last ``context_len`` (``last``, a training window's span), at every step the ``context_len`` nearest the
    observation (``nearest``, REGENT's retrieved context), or ``auto``: each group as it was trained."""

    def __init__(self, model, config: dict[str, Any], metadata: dict[str, dict[str, Any]], device: torch.device,
                 seed: int = 0, steps: int | None = None, retrieval_lambda: float = 0.0, prompt_select: str = "auto"):
        if retrieval_lambda < 0:
            raise ConfigError(f"retrieval_lambda must be >= 0 (0: the model alone), got {retrieval_lambda}")
        if prompt_select not in PROMPT_SELECTS:
            raise ConfigError(f"prompt_select must be one of {', '.join(PROMPT_SELECTS)}, got {prompt_select!r}")
        self.retrieval_lambda, self.prompt_select = float(retrieval_lambda), prompt_select
        self.model, self.config, self.metadata, self.device = model, config, metadata, device
        self.context_len = int(model.cfg.context_len) if model is not None else int(config["model"]["context_len"])
        self.steps = steps or (model.cfg.flow_steps if model is not None else 0)
        self.seed = seed
        self.task: str | None = None
        self.actions_taken = 0  # rows decoded over the agent's life (for throughput figures)
        self.state = None  # the layout's inference state, made at each reset
        if model is not None and not model.reads_nearest_prompt and prompt_select == "nearest":
            raise ConfigError(f"a {model.layout!r} checkpoint reads its prompt as a chronological stream: "
                              f"prompt_select must be 'last' or 'auto', got {prompt_select!r}")
        if model is not None:
            model.eval()
        self.autocast = (lambda: torch.autocast("cuda", dtype=torch.bfloat16)) if device.type == "cuda" \
            else nullcontext

    @classmethod
    def load(cls, ckpt_dir: str | Path, device: str = "auto", seed: int = 0, steps: int | None = None,
             retrieval_lambda: float = 0.0, prompt_select: str = "auto") -> "Agent":
        dev = torch.device("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else torch.device(device)
        model, config, metadata, ck = load_checkpoint(ckpt_dir, dev)
        check_metadata(metadata, model.cfg, ck / META_FILE)  # what reset() reads: fail here, naming the file
        return cls(model, config, metadata, dev, seed=seed, steps=steps, retrieval_lambda=retrieval_lambda,
                   prompt_select=prompt_select)

    def selects_nearest(self, group: str) -> bool:
        """Whether the model reads the nearest prompt transitions for a task of ``group`` (``prompt_select``)."""
        if self.prompt_select == "auto":
            return (self.model is None or self.model.reads_nearest_prompt) \
                and group in nearest_groups(self.config, self.metadata)
        return self.prompt_select == "nearest"

    @property
    def tasks(self) -> list[str]:
        return sorted(self.metadata)

    def add_task(self, task_name: str, group: str, *, obs_mean: Sequence[float] | None = None,
                 obs_std: Sequence[float] | None = None, reward_scale: float = 1.0,
                 random_score: float | None = None, demonstrator_score: float | None = None) -> None:
        """Let the agent act on a new task of a group it knows (the authors' ``add_task``), with its observation
        statistics or else the group's training tasks' pooled. The scores only normalise evaluation."""
        if task_name in self.metadata:
            raise ConfigError(f"task {task_name!r} is already in this checkpoint")
        members = [m for m in self.metadata.values() if m["group_name"] == group]
        if not members:
            raise _unknown("group", group, sorted({m["group_name"] for m in self.metadata.values()}))
        obs_dim = int(members[0]["observation_shape"]["proprio"][0])
        if obs_mean is None or obs_std is None:
            from ..data.catalog import pooled_stats
            train = [m for m in members if m.get("split") == "train"] or members
            gm, gs = pooled_stats([m.get("transitions", 1) for m in train], [m["obs_mean"] for m in train],
                                  [m["obs_std"] for m in train])
            obs_mean = gm if obs_mean is None else obs_mean
            obs_std = gs if obs_std is None else obs_std
        for name, v in (("obs_mean", obs_mean), ("obs_std", obs_std)):
            if np.asarray(v).shape != (obs_dim,):
                raise ConfigError(f"{name} for {task_name!r} has shape {np.asarray(v).shape}; group {group!r} "
                                  f"has {obs_dim}-dimensional observations")
        self.metadata[task_name] = {
            "group_name": group, "domain": members[0].get("domain"), "observation_shape": {"proprio": [obs_dim]},
            "action_dim": int(members[0]["action_dim"]), "reward_scale": float(reward_scale),
            "obs_mean": np.asarray(obs_mean, np.float64).tolist(), "obs_std": np.asarray(obs_std, np.float64).tolist(),
            "split": "new", "random_score": random_score, "demonstrator_score": demonstrator_score}

    def reset(self, task_name: str | Sequence[str], prompt: Mapping[str, np.ndarray] | tuple | Sequence | None = None,
              num_envs: int = 1, seeds: Sequence[int] | None = None) -> None:
        """Start ``num_envs`` fresh contexts for ``task_name``. ``prompt``: None (online), a mapping of raw
        ``observations``, ``actions``, ``rewards`` (optional ``step_nums``, 0 at an episode's first step, for an AD
        stream), or ``(dataset_dir, count)``: the task's last ``count`` transitions there. Offline, only an AD agent
        adds to its context. ``task_name`` may be a list of tasks of one group: ``num_envs`` rows per task (task k's
        env j is row k * num_envs + j) share one forward per step, ``prompt`` is None or one per task, ``seeds`` has
        one entry per row; each row has its own task's statistics and noise, so it acts as it would alone."""
        names = [task_name] if isinstance(task_name, str) else list(task_name)
        if not names:
            raise ConfigError("reset needs at least one task")
        for name in names:
            if name not in self.metadata:
                raise _unknown("task", name, self.tasks)
        metas = [self.metadata[n] for n in names]
        groups = sorted({m["group_name"] for m in metas})
        if len(groups) > 1:
            raise ConfigError(f"tasks batched in one reset must share a group; got groups {groups}")
        prompts = [prompt] * len(names) if isinstance(task_name, str) or prompt is None else list(prompt)
        if len(prompts) != len(names):
            raise ConfigError(f"{len(prompts)} prompts for {len(names)} tasks; give one per task or None")
        if any(p is None for p in prompts) and any(p is not None for p in prompts):
            raise ConfigError("batched tasks must all be online (prompt None) or all offline")
        per = int(num_envs)
        m = metas[0]
        self.task, self.group, self.row_tasks = names[0], m["group_name"], [n for n in names for _ in range(per)]
        self.num_envs = len(self.row_tasks)
        self.obs_dim, self.act_dim = int(m["observation_shape"]["proprio"][0]), int(m["action_dim"])
        rows = lambda key: np.repeat(np.stack([np.asarray(x[key], np.float32) for x in metas]), per, 0)  # noqa: E731
        self.obs_mean = rows("obs_mean")
        self.obs_std = rows("obs_std") + np.float32(1e-6)
        self.reward_scale = np.repeat(np.array([float(x.get("reward_scale", 1.0)) for x in metas], np.float32), per)
        E, L = self.num_envs, self.context_len
        self.offline = prompts[0] is not None
        ps = [None if pr is None else self._prompt(pr, name) for name, pr in zip(names, prompts)]
        # the prompts, kept whole: the pool that the retrieval searches and the model's context comes from
        P = max([L] + [len(p["rewards"]) for p in ps if p is not None])
        self.retrieving = self.selects_nearest(self.group) and P > L  # the context chosen anew at every act
        self.pool_obs = np.zeros((E, P, self.obs_dim), np.float32)
        self.pool_act = np.zeros((E, P, self.act_dim), np.float32)
        self.pool_rew = np.zeros((E, P), np.float32)
        self.pool_len = np.zeros(E, np.int64)
        ctx_start = np.zeros((E, P), bool)  # episode starts of the prompts (what a stream reads)
        for k, p in enumerate(ps):
            if p is None:
                continue
            n = min(len(p["rewards"]), P)
            r = slice(k * per, (k + 1) * per)
            self.pool_obs[r, :n] = (p["observations"][-n:] - self.obs_mean[r][:, None]) / self.obs_std[r][:, None]
            self.pool_act[r, :n] = p["actions"][-n:]
            self.pool_rew[r, :n] = p["rewards"][-n:] * self.reward_scale[r][:, None]
            if "step_nums" in p:
                ctx_start[r, :n] = p["step_nums"][-n:] == 0
            self.pool_len[r] = n
        if P > L:  # the model's context: the pool's last L, or its L nearest filled at every act
            self.ctx_len = np.minimum(self.pool_len, L)
            last = np.clip(self.pool_len[:, None] - self.ctx_len[:, None] + np.arange(L)[None], 0, P - 1)
            ix = np.arange(E)[:, None]
            self.ctx_obs, self.ctx_act = self.pool_obs[ix, last], self.pool_act[ix, last]
            self.ctx_rew, ctx_start = self.pool_rew[ix, last], ctx_start[ix, last]
        else:  # the context is the pool: the same arrays, and online they grow FIFO
            self.ctx_obs, self.ctx_act, self.ctx_rew, self.ctx_len = \
                self.pool_obs, self.pool_act, self.pool_rew, self.pool_len
        with torch.no_grad(), self.autocast():
            # no model (the retrieval policy): a state that keeps nothing, the context read as it is
            self.state = ContextState(None, self.group, self.device) if self.model is None else \
                self.model.new_state(self.group, E, self.act_dim, self.device, recompute=self.retrieving)
            for n in sorted(set(self.ctx_len.tolist()) - {0}):  # the prompts, written once
                rows = np.flatnonzero(self.ctx_len == n)
                self.state.prompt(rows, self.ctx_obs[rows, :n], self.ctx_act[rows, :n], self.ctx_rew[rows, :n],
                                  ctx_start[rows, :n])
        seeds = list(seeds) if seeds is not None else [self.seed * 100_003 + i for i in range(E)]
        if len(seeds) != E:
            raise ConfigError(f"seeds has {len(seeds)} entries for {E} env(s)")
        self.generators = [torch.Generator().manual_seed(int(s)) for s in seeds]
        self._pending: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def _prompt(self, prompt, task: str) -> dict[str, np.ndarray]:
        """``task``'s prompt: its history's end for ``(dataset_dir, count)``, else the mapping checked, as float32."""
        if isinstance(prompt, tuple):
            from ..data.prompts import prompt_from_dataset
            root, count = prompt
            return prompt_from_dataset(root, task, int(count))
        p = {k: np.asarray(prompt[k], np.float32) for k in ("observations", "actions", "rewards")}
        p["rewards"] = p["rewards"].reshape(-1)
        n = len(p["rewards"])
        if p["observations"].shape != (n, self.obs_dim) or p["actions"].shape != (n, self.act_dim):
            raise ConfigError(f"prompt for {task!r}: expected observations ({n}, {self.obs_dim}) and actions "
                              f"({n}, {self.act_dim}), got {p['observations'].shape} and {p['actions'].shape}")
        if "step_nums" in prompt:
            p["step_nums"] = np.asarray(prompt["step_nums"], np.float32).reshape(-1)
            if len(p["step_nums"]) != n:
                raise ConfigError(f"prompt for {task!r}: step_nums has {len(p['step_nums'])} entries for "
                                  f"{n} transitions")
        for k, v in p.items():
            if not np.all(np.isfinite(v)):
                raise ConfigError(f"prompt for {task!r}: {k} holds NaN or inf")
        return p

    def _norm(self, obs: np.ndarray) -> np.ndarray:
        return ((obs - self.obs_mean) / self.obs_std).astype(np.float32)

    def act(self, observations: np.ndarray, active: np.ndarray | None = None,
            noise: np.ndarray | None = None) -> np.ndarray:
        """Actions (num_envs, act_dim), or (act_dim,) for one 1-D observation; envs not ``active`` keep their context
        and get NaN. ``noise`` (num_envs, act_dim): the flow's start, to compare conditions on the same draws."""
        if self.task is None:
            raise FlowDPTError("call agent.reset(task_name) before agent.act")
        obs = np.asarray(observations, np.float32)
        single = obs.ndim == 1
        obs = obs.reshape(1, -1) if single else obs
        if obs.shape != (self.num_envs, self.obs_dim):
            raise ConfigError(f"task {self.task!r} expects observations of shape ({self.num_envs}, {self.obs_dim})"
                              f"{' or (' + str(self.obs_dim) + ',)' if self.num_envs == 1 else ''}, got "
                              f"{np.asarray(observations).shape}")
        if not np.all(np.isfinite(obs)):
            bad = sorted(set(np.argwhere(~np.isfinite(obs))[:, 0].tolist()))
            names = sorted({self.row_tasks[i] for i in bad})
            raise ConfigError(f"observation for env(s) {bad} of task(s) {', '.join(map(repr, names))} holds NaN or inf")
        act_mask = np.ones(self.num_envs, bool) if active is None else np.asarray(active, bool)
        rows = np.flatnonzero(act_mask)
        qn = self._norm(obs)
        out = np.full((self.num_envs, self.act_dim), np.nan, np.float32)
        if len(rows):
            out[rows] = self._decide(rows, qn, noise)
            self.actions_taken += len(rows)
        self._pending = (qn, out, act_mask)
        return out[0] if single else out

    def _retrieve(self, rows: np.ndarray, d: np.ndarray) -> None:
        """Fill the context of ``rows`` with the ``context_len`` pool transitions nearest their observations,
        nearest first (``d``: the rows' ``square_distances`` to the pool)."""
        L = self.context_len
        near = np.argpartition(d, L - 1, axis=1)[:, :L]
        near = np.take_along_axis(near, np.argsort(np.take_along_axis(d, near, 1), 1, kind="stable"), 1)
        ix = rows[:, None]
        self.ctx_obs[rows], self.ctx_act[rows], self.ctx_rew[rows] = \
            self.pool_obs[ix, near], self.pool_act[ix, near], self.pool_rew[ix, near]

    def _decide(self, rows: np.ndarray, qn: np.ndarray, noise: np.ndarray | None) -> np.ndarray:
        """Actions of the active ``rows`` (len(rows), act_dim) for normalised observations ``qn``: the flow
        head's decode, mixed with the nearest prompt state's action when ``retrieval_lambda`` > 0."""
        mix = np.flatnonzero(self.pool_len[rows] > 0) if self.retrieval_lambda else []
        # one distance computation serves both the retrieved context and the mix
        sq = square_distances(self.pool_obs[rows], self.pool_len[rows], qn[rows]) \
            if self.retrieving or len(mix) else None
        if self.retrieving:
            self._retrieve(rows, sq)
        if noise is None:
            noise = torch.stack([torch.randn(self.act_dim, generator=self.generators[i]) for i in rows])
        else:
            noise = torch.as_tensor(np.asarray(noise, np.float32).reshape(self.num_envs, self.act_dim)[rows])
        noise = noise.to(self.device)
        with torch.no_grad(), self.autocast():
            a = self.state.act(rows, qn[rows], (self.ctx_obs, self.ctx_act, self.ctx_rew, self.ctx_len), noise,
                               self.steps)
        out = a.float().cpu().numpy()
        if len(mix):
            r = rows[mix]
            j, d, dmax = nearest_context(sq[mix])
            w = np.exp(-self.retrieval_lambda * d / np.maximum(dmax, 1e-8))[:, None]
            out[mix] = w * self.pool_act[r, j] + (1.0 - w) * out[mix]
        return out

    def observe(self, rewards, dones=None) -> None:
        """Record the transition of the last ``act`` for each active env. The context is kept across episodes;
        only an AD agent (which appends offline too) pads its next token after an episode end (``dones``)."""
        if self._pending is None:
            raise FlowDPTError("agent.observe must follow agent.act")
        qn, a, mask = self._pending
        self._pending = None
        r = np.asarray(rewards, np.float32).reshape(-1)
        if r.shape[0] != self.num_envs:
            raise ConfigError(f"expected {self.num_envs} rewards, got {r.shape[0]}")
        d = np.zeros(self.num_envs, bool) if dones is None else np.asarray(dones, bool).reshape(-1)
        if d.shape[0] != self.num_envs:
            raise ConfigError(f"expected {self.num_envs} dones, got {d.shape[0]}")
        rs = r * self.reward_scale
        grows = not self.offline and self.state.context_grows
        if grows:
            L = self.context_len
            for i in np.flatnonzero(mask):
                n = int(self.ctx_len[i])
                if n == L:  # FIFO: drop the oldest transition
                    for buf in (self.ctx_obs, self.ctx_act, self.ctx_rew):
                        buf[i, :-1] = buf[i, 1:]
                    n -= 1
                self.ctx_obs[i, n], self.ctx_act[i, n], self.ctx_rew[i, n] = qn[i], a[i], rs[i]
                self.ctx_len[i] = n + 1
        with torch.no_grad(), self.autocast():
            self.state.observe(mask, qn, a, rs, d, grows)

    def context(self, env: int = 0) -> dict[str, np.ndarray]:
        """The current context of one env (normalised observations, raw actions, scaled rewards); for an AD
        agent, its prompt (its stream lives in the model's cache)."""
        n = int(self.ctx_len[env])
        return {"observations": self.ctx_obs[env, :n].copy(), "actions": self.ctx_act[env, :n].copy(),
                "rewards": self.ctx_rew[env, :n].copy()}
