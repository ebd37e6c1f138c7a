"""CachedFlowDPT, top to bottom: the cached-context layout (``layout: cached``), beyond the paper. In the paper's
layout every context token attends to the query, so nothing can be kept between actions. Here context tokens (and
BOS) attend to themselves only; query tokens attend to BOS, a prefix of the context and themselves. A context
token's keys and values then depend on its own transition alone: computed once when it arrives, and kept. With no
positional encoding the query's attention is a function of the set, so the online FIFO drop of the oldest
transition is an overwrite of its slot.

Training puts ``cached_queries`` query copies after the context, copy j seeing the first k_j context tokens (k_j
evenly spaced over 0..L, ends included): the paper's loss at every prefix, sampled. The modules are the paper
model's (same names): the layouts differ only in who attends to whom."""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

from ..errors import ConfigError
from .config import ModelConfig
from .flowdpt import Block, ContextState, Encoder, GroupedModel, _norm, loss_outputs, module_key


class CachedEncoder(Encoder):
    """The paper model's per-group encoders and BOS; here the query and the context are encoded apart."""

    def query(self, group: str, query_obs: torch.Tensor) -> torch.Tensor:
        """(B, d): cat(obs_emb(query), 0)."""
        q = self.obs_encoders[module_key(group)](query_obs)
        return torch.cat([q, q.new_zeros(q.shape[0], self.cfg.act_emb + self.cfg.rew_emb)], dim=-1)

    def context(self, group: str, obs: torch.Tensor, act: torch.Tensor, rew: torch.Tensor) -> torch.Tensor:
        """(B, n, d) context tokens (no BOS)."""
        k = module_key(group)
        return torch.cat([self.obs_encoders[k](obs), self.acs_encoders[k](act), self.rews_encoders[k](rew)], -1)


def context_step(block: Block, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(next x, keys, values) of one block for context tokens, each attending to itself alone (output: its value)."""
    _, k, v = block.qkv(x)
    return block.finish(x, v), k, v


def query_step(block: Block, x: torch.Tensor, ck: torch.Tensor, cv: torch.Tensor,
               visible: torch.Tensor) -> torch.Tensor:
    """One block for query tokens x (B, m, d) over context keys/values ck, cv (B, H, n, hd): query j sees
    the context slots where ``visible`` (B or 1, m, n) is True, and itself (never another query)."""
    q, k, v = block.qkv(x)
    m = q.shape[2]
    own = torch.eye(m, dtype=torch.bool, device=x.device).expand(visible.shape[0], m, m)
    mask = torch.cat([visible, own], dim=-1)[:, None]  # (B, 1, m, n + m)
    return block.finish(x, block.attend(q, torch.cat([ck, k], dim=2), torch.cat([cv, v], dim=2), mask))


def decode_step(block: Block, x: torch.Tensor, keys: torch.Tensor, vals: torch.Tensor,
                mask: torch.Tensor | None) -> torch.Tensor:
    """One block for one query token per row (B, 1, d) over a cache whose last slot is scratch: the query's own
    key and value go there, so the cache is not concatenated. ``mask``: None when every slot is visible."""
    q, k, v = block.qkv(x)
    keys[:, :, -1:], vals[:, :, -1:] = k, v
    return block.finish(x, block.attend(q, keys, vals, mask))


class ContextCache:
    """Per-block keys and values of one group's rows: slot 0 is BOS, a row's transitions fill slots 1..L and
    then overwrite the oldest (FIFO), slot L + 1 is the acting query's own (``decode_step``)."""

    def __init__(self, keys: list[torch.Tensor], values: list[torch.Tensor], context_len: int):
        self.keys, self.values = keys, values          # per block: (B, H, 2 + L, hd)
        B = keys[0].shape[0]
        self.context_len = context_len
        self.filled = torch.zeros(B, dtype=torch.long, device=keys[0].device)  # real transitions held
        self.written = torch.zeros(B, dtype=torch.long, device=keys[0].device)  # transitions ever written

    def mask(self, rows: torch.Tensor | None = None) -> torch.Tensor | None:
        """(R, 1, 1, 2 + L) mask of the rows (None: all): BOS, the filled slots and scratch; None if all filled."""
        filled = self.filled if rows is None else self.filled[rows]
        if filled.device.type != "meta" and bool((filled == self.context_len).all()):  # (meta: FLOP counting)
            return None
        slots = torch.arange(2 + self.context_len, device=filled.device)
        return ((slots[None] == 0) | (slots[None] <= filled[:, None]) | (slots[None] == 1 + self.context_len)
                )[:, None, None]


# ------------------------------------------------------------------------------------------------ model
def prefix_sizes(copies: int, L: int) -> torch.Tensor:
    """Context sizes k_j seen by the training query copies: evenly spaced over 0..L, ends included."""
    return torch.linspace(0, L, max(2, min(copies, L + 1))).round().long().unique()


class CachedFlowDPT(GroupedModel):
    layout = "cached"
    encoder_class = CachedEncoder

    @classmethod
    def check_data(cls, data: Any) -> None:
        pass  # every DPT data option, distinct query states per copy included

    @classmethod
    def queries_per_sequence(cls, cfg: ModelConfig, data: Any) -> int:
        """One query state per copy with ``data.distinct_queries``, else one shared by every copy."""
        return len(prefix_sizes(cfg.cached_queries, cfg.context_len)) if data.distinct_queries else 1

    def prefixes(self, L: int) -> torch.Tensor:
        return prefix_sizes(self.cfg.cached_queries, L)

    def _run(self, ctx: torch.Tensor, q: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
        """Queries (B, m, d) through every block over BOS + context tokens ctx (B, n, d): hidden (B, m, d)."""
        x = torch.cat([self.encoder.bos.to(ctx.dtype).expand(ctx.shape[0], 1, -1), ctx], dim=1)
        for b in self.transformer.blocks:
            x, k, v = context_step(b, x)
            q = query_step(b, q, k, v, visible)
        return self.transformer.ln_f(q)

    def loss(self, batch: Sequence) -> dict[str, torch.Tensor]:
        """Training loss: the head's loss at every query copy (a context prefix each); NaN at prefixes no copy saw."""
        L = batch[0].context_observations.shape[1]
        ks = self.prefixes(L).to(batch[0].query_observation.device)
        slots = torch.arange(1 + L, device=ks.device)
        visible = ((slots[None] == 0) | (slots[None] <= ks[:, None]))[None]  # (1, m, 1 + L)
        # each group's rows through its own encoders, then the blocks once over the whole batch
        ctx = torch.cat([self.encoder.context(g.group, g.context_observations, g.context_actions,
                                              g.context_rewards) for g in batch], dim=0)
        # one query for every copy, or (data.distinct_queries) a query state of its own per copy
        q = torch.cat([self.encoder.query(g.group, g.query_observation.flatten(0, -2)).view(
            *g.query_observation.shape[:-1], -1) for g in batch], dim=0)
        if q.dim() == 3 and q.shape[1] != len(ks):
            raise ConfigError(f"the batch has {q.shape[1]} query states per sequence, the model {len(ks)} copies")
        h = self._run(ctx, q if q.dim() == 3 else q.unsqueeze(1).expand(-1, len(ks), -1), visible)
        losses, start = [], 0
        for g in batch:
            n = g.query_observation.shape[0]
            target = g.target_action.to(h.dtype)
            target = target if target.dim() == 3 else target.unsqueeze(1).expand(-1, len(ks), -1)
            losses.append(self.head[g.group].loss(h[start:start + n], target))  # (n, m)
            start += n
        return loss_outputs(torch.cat(losses, dim=0), positions=ks, width=L + 1)

    # ------------------------------------------------------------------------------------------ inference
    def new_state(self, group: str, rows: int, act_dim: int, device: torch.device,
                  recompute: bool = False) -> ContextState:
        """Each row's kept keys and values, or with ``recompute`` the paper layout's state over ``act``."""
        return ContextState(self, group, device) if recompute else CachedState(self, group, rows, device)

    @torch.no_grad()
    def new_cache(self, rows: int, device: torch.device | str, dtype: torch.dtype = torch.float32) -> ContextCache:
        """An empty cache for ``rows`` rows: BOS's keys and values in slot 0 of every block."""
        H, hd, L = self.cfg.n_heads, self.cfg.d_model // self.cfg.n_heads, self.cfg.context_len
        keys = [torch.zeros(rows, H, 2 + L, hd, device=device, dtype=dtype) for _ in self.transformer.blocks]
        values = [torch.zeros_like(k) for k in keys]
        x = self.encoder.bos.to(device=device, dtype=dtype)[None]  # (1, 1, d)
        for b, kk, vv in zip(self.transformer.blocks, keys, values):
            x, k, v = context_step(b, x)
            kk[:, :, :1], vv[:, :, :1] = k, v
        return ContextCache(keys, values, L)

    @torch.no_grad()
    def append(self, cache: ContextCache, group: str, rows: torch.Tensor, obs: torch.Tensor, act: torch.Tensor,
               rew: torch.Tensor) -> None:
        """Write n transitions per row of the cache rows ``rows`` into their next slots (FIFO), nothing recomputed."""
        n = obs.shape[1]
        if n == 0:
            return
        x = self.encoder.context(group, obs, act, rew).to(cache.keys[0].dtype)
        slot = 1 + (cache.written[rows, None] + torch.arange(n, device=rows.device)[None]) % cache.context_len
        for b, kk, vv in zip(self.transformer.blocks, cache.keys, cache.values):
            x, k, v = context_step(b, x)
            # (R, H, n, hd) into (rows, :, slot): advanced indexing pairs each row with its own slots
            kk[rows[:, None], :, slot] = k.transpose(1, 2)
            vv[rows[:, None], :, slot] = v.transpose(1, 2)
        cache.written[rows] += n
        cache.filled[rows] = torch.clamp(cache.filled[rows] + n, max=cache.context_len)

    @torch.no_grad()
    def act_cached(self, group: str, cache: ContextCache, rows: torch.Tensor | None, query_obs: torch.Tensor,
                   noise: torch.Tensor | None = None, generator: torch.Generator | None = None,
                   steps: int | None = None) -> torch.Tensor:
        """Actions (R, a) of the cache rows ``rows`` (None: all, no gather): one query token per block."""
        q = self.encoder.query(group, query_obs).unsqueeze(1).to(cache.keys[0].dtype)
        pick = (lambda t: t) if rows is None else (lambda t: t[rows])  # noqa: E731
        mask = cache.mask(rows)  # once for every block
        for b, kk, vv in zip(self.transformer.blocks, cache.keys, cache.values):
            q = decode_step(b, q, pick(kk), pick(vv), mask)
        h = _norm(self.transformer.ln_f, q)[:, 0]
        return self.head[group].sample(h, steps or self.cfg.flow_steps, noise=noise, generator=generator)

    @torch.no_grad()
    def act(self, group: str, query_obs: torch.Tensor, ctx_obs: torch.Tensor, ctx_act: torch.Tensor,
            ctx_rew: torch.Tensor, ctx_len: torch.Tensor | None = None, noise: torch.Tensor | None = None,
            generator: torch.Generator | None = None, steps: int | None = None) -> torch.Tensor:
        """Actions from right-padded contexts, recomputed: for retrieved contexts, and what the cache must equal."""
        B, L = ctx_obs.shape[:2]
        if ctx_len is None:
            ctx_len = torch.full((B,), L, dtype=torch.long, device=query_obs.device)
        ctx = self.encoder.context(group, ctx_obs, ctx_act, ctx_rew)
        q = self.encoder.query(group, query_obs).unsqueeze(1)
        slots = torch.arange(1 + L, device=ctx_len.device)
        visible = ((slots[None] == 0) | (slots[None] <= ctx_len[:, None]))[:, None]
        h = self._run(ctx, q, visible)[:, 0]
        return self.head[group].sample(h, steps or self.cfg.flow_steps, noise=noise, generator=generator)


class CachedState(ContextState):
    """The cached layout's inference state: the rows' ``ContextCache``, a new transition one token per block."""

    def __init__(self, model: CachedFlowDPT, group: str, rows: int, device: torch.device):
        super().__init__(model, group, device)
        self.rows = rows
        self.cache = model.new_cache(rows, device, torch.bfloat16 if device.type == "cuda" else torch.float32)

    def _write(self, rows: np.ndarray, obs: np.ndarray, act: np.ndarray, rew: np.ndarray) -> None:
        t = self._t
        self.model.append(self.cache, self.group, t(rows), t(obs), t(act), t(rew))

    def prompt(self, rows: np.ndarray, obs: np.ndarray, act: np.ndarray, rew: np.ndarray, starts: np.ndarray) -> None:
        self._write(rows, obs, act, rew)

    def act(self, rows: np.ndarray, query: np.ndarray, context: tuple[np.ndarray, ...], noise: torch.Tensor,
            steps: int) -> torch.Tensor:
        every = len(rows) == self.rows  # then no gather of the cache
        return self.model.act_cached(self.group, self.cache, None if every else self._t(rows), self._t(query),
                                     noise=noise, steps=steps)

    def observe(self, mask: np.ndarray, query: np.ndarray, actions: np.ndarray, rewards: np.ndarray,
                dones: np.ndarray, grows: bool) -> None:
        rows = np.flatnonzero(mask)
        if grows and len(rows):
            self._write(rows, query[rows, None], actions[rows, None], rewards[rows, None])
