"""ADModel, top to bottom: the Algorithm Distillation baseline (``layout: ad``), Vintix I's model (REFERENCE.md §5).

A learning history is read in order, token_t = cat(obs_emb(o_t), act_emb(a_{t-1}), rew_emb(r_{t-1})); at an
episode's first step (step_num == 0) the previous action and reward belong to another episode, so their embeddings
are learned padding (Vintix I's rule). Each position predicts the action taken, a_t: no query, no relabelling.

Positions enter as ALiBi biases (Vintix I's), -slope_h * (i - j) on the logits; each token attends to itself and
the ``context_len - 1`` tokens before it: in a training window (``context_len`` tokens) the plain causal mask,
online the same banded mask over the stream. ALiBi depends on distances only, so the KV cache is a ring buffer
that stores each slot's step index and never rolls (a deep layer's keys still carry what slid out below it, as
in Vintix I's rolling cache). The modules are the DPT model's (same names): the comparison with DPT isolates
the sequence (chronological stream vs query + context), not the parts."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
import torch
import torch.nn as nn
from torch.utils.data import Dataset

from ..data.windows import ADDataset, collate_windows
from ..errors import ConfigError
from .config import ModelConfig
from .flowdpt import Block, ContextState, Encoder, GroupedModel, loss_outputs, module_key


# ------------------------------------------------------------------------------------------------ ALiBi
def alibi_slopes(n_heads: int) -> torch.Tensor:
    """Press et al.'s slopes 2^(-8 i / n), i = 1..n, for a power-of-two n; otherwise those of the power of
    two below n, then every other slope of the power above (the reference rule Vintix I passes to flash-attn)."""
    if n_heads < 1:
        raise ConfigError(f"n_heads must be >= 1, got {n_heads}")

    def geometric(n: int) -> list[float]:
        return [2.0 ** (-8.0 * (i + 1) / n) for i in range(n)]

    m = 2 ** int(math.floor(math.log2(n_heads)))
    return torch.tensor(geometric(m) + geometric(2 * m)[0::2][:n_heads - m])


def alibi_bias(slopes: torch.Tensor, q_step: torch.Tensor, k_step: torch.Tensor, window: int,
               k_valid: torch.Tensor | None = None) -> torch.Tensor:
    """Bias (B, H, n, m) of queries at q_step (B, n) over keys at k_step (B, m): -slope * distance where
    0 <= distance < window (and the key is valid), -inf elsewhere."""
    dist = q_step[:, :, None] - k_step[:, None, :]  # (B, n, m)
    ok = (dist >= 0) & (dist < window)
    if k_valid is not None:
        ok &= k_valid[:, None, :]
    bias = -slopes.to(torch.float32)[None, :, None, None] * dist[:, None].to(torch.float32)
    return bias.masked_fill(~ok[:, None], float("-inf"))


def block_step(block: Block, x: torch.Tensor, bias: torch.Tensor,
               past: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, ...]:
    """One pre-LN block for tokens x (B, n, d) attending to ``past`` keys/values (B, H, m, hd), if any, then to
    themselves, under ``bias`` (B or 1, H, n, m + n). Returns (next x, this block's keys, values of x)."""
    q, k, v = block.qkv(x)
    keys, vals = (k, v) if past is None else (torch.cat([past[0], k], 2), torch.cat([past[1], v], 2))
    return block.finish(x, block.attend(q, keys, vals, bias.to(q.dtype))), k, v


# ---------------------------------------------------------------------------------------------- tokens
class ADEncoder(Encoder):
    """The DPT encoders, with learned padding of the previous action and reward at episode starts, and no BOS."""

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        del self.bos
        self.act_pad = nn.Parameter(torch.randn(cfg.act_emb))
        self.rew_pad = nn.Parameter(torch.randn(cfg.rew_emb))

    def tokens(self, group: str, obs: torch.Tensor, prev_act: torch.Tensor, prev_rew: torch.Tensor,
               episode_start: torch.Tensor) -> torch.Tensor:
        """(B, T, d) from obs, the previous action and reward, and the episode-start flags that pad the latter."""
        k = module_key(group)
        start = episode_start.bool().unsqueeze(-1)
        o = self.obs_encoders[k](obs)
        a = torch.where(start, self.act_pad.to(o.dtype), self.acs_encoders[k](prev_act).to(o.dtype))
        r = torch.where(start, self.rew_pad.to(o.dtype), self.rews_encoders[k](prev_rew).to(o.dtype))
        return torch.cat([o, a, r], dim=-1)


# ---------------------------------------------------------------------------------------------- cache
@dataclass
class ADCache:
    """Per-block keys and values of each row's last ``context_len`` tokens, in a ring: step s lives in slot
    s % context_len, and ``slot_step`` says which step each slot holds (-1: empty), all ALiBi needs."""

    keys: list[torch.Tensor]    # per block: (B, H, L, hd)
    values: list[torch.Tensor]
    slot_step: torch.Tensor     # (B, L)
    written: torch.Tensor       # (B,) tokens written so far: the next token's step index

    @property
    def context_len(self) -> int:
        return self.slot_step.shape[1]


@dataclass
class PendingToken:
    """A token that has been attended to but not yet written to the cache (``ADModel.commit`` writes it)."""

    rows: torch.Tensor | None   # cache rows (None: every row)
    keys: list[torch.Tensor]    # per block: (R, H, 1, hd)
    values: list[torch.Tensor]


# ------------------------------------------------------------------------------------------------ model
class ADModel(GroupedModel):
    layout = "ad"
    reads_nearest_prompt = False  # a prompt is a chronological stream, never reordered
    has_query = False  # a window of the stream: no context to swap for another task's
    encoder_class = ADEncoder

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        self._slopes: torch.Tensor | None = None  # not a buffer: a checkpoint holds weights only

    def slopes(self, device: torch.device) -> torch.Tensor:
        """The heads' ALiBi slopes (H,) on ``device``."""
        if self._slopes is None or self._slopes.device != device:
            self._slopes = alibi_slopes(self.cfg.n_heads).to(device)
        return self._slopes

    @classmethod
    def training_data(cls, cfg: ModelConfig, data: Any, **common: Any) -> tuple[Dataset, Callable]:
        """Chronological windows with the taken actions as targets (data/windows.py)."""
        cls.check_data(data)
        for k in ("independent_query", "context_query", "nearest_windows", "nearest_domains", "augment",
                  "augment_domains"):
            if getattr(data, k):
                raise ConfigError(f"data.{k} has no meaning for model.layout: ad (an AD window has no query); "
                                  f"set it to 0")
        return ADDataset(data.root, cfg.context_len, data.tasks, **common), collate_windows

    @classmethod
    def tokens_per_sequence(cls, cfg: ModelConfig) -> int:
        """No BOS and no query: a window of the stream."""
        return cfg.context_len

    def _stream(self, x: torch.Tensor) -> torch.Tensor:
        """Hidden states (B, T, d) of a whole stream of tokens x, each seeing the context_len up to itself."""
        pos = torch.arange(x.shape[1], device=x.device)[None]
        bias = alibi_bias(self.slopes(x.device), pos, pos, self.cfg.context_len)
        for b in self.transformer.blocks:
            x = block_step(b, x, bias)[0]
        return self.transformer.ln_f(x)

    def hidden(self, batch: Sequence) -> torch.Tensor:
        """Hidden states (B, T, d): each group's rows (WindowBatch-likes) through its encoders, then the blocks."""
        return self._stream(torch.cat([self.encoder.tokens(g.group, g.observations, g.prev_actions, g.prev_rewards,
                                                           g.episode_start) for g in batch], dim=0))

    def loss(self, batch: Sequence) -> dict[str, torch.Tensor]:
        """Training loss: the head's loss for the taken action at every position (0: a token that sees nothing)."""
        h = self.hidden(batch)
        losses, start = [], 0
        for g in batch:
            n = len(g)
            losses.append(self.head[g.group].loss(h[start:start + n], g.target_actions.to(h.dtype)))  # (n, T)
            start += n
        return loss_outputs(torch.cat(losses, dim=0))

    @torch.no_grad()
    def act(self, group: str, obs: torch.Tensor, prev_act: torch.Tensor, prev_rew: torch.Tensor,
            episode_start: torch.Tensor, noise: torch.Tensor | None = None,
            generator: torch.Generator | None = None, steps: int | None = None) -> torch.Tensor:
        """Actions (B, a) at the last step of whole streams, recomputed (what the cache must equal)."""
        h = self._stream(self.encoder.tokens(group, obs, prev_act, prev_rew, episode_start))[:, -1]
        return self.head[group].sample(h, steps or self.cfg.flow_steps, noise=noise, generator=generator)

    # ------------------------------------------------------------------------------------------ inference
    def new_state(self, group: str, rows: int, act_dim: int, device: torch.device,
                  recompute: bool = False) -> "ADState":
        return ADState(self, group, rows, act_dim, device)

    @torch.no_grad()
    def new_cache(self, rows: int, device: torch.device | str, dtype: torch.dtype = torch.float32) -> ADCache:
        H, hd, L = self.cfg.n_heads, self.cfg.d_model // self.cfg.n_heads, self.cfg.context_len
        keys = [torch.zeros(rows, H, L, hd, device=device, dtype=dtype) for _ in self.transformer.blocks]
        return ADCache(keys, [torch.zeros_like(k) for k in keys],
                       torch.full((rows, L), -1, dtype=torch.long, device=device),
                       torch.zeros(rows, dtype=torch.long, device=device))

    def _extend(self, cache: ADCache, rows: torch.Tensor | None,
                x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor], list[torch.Tensor]]:
        """(hidden, keys, values) of n new tokens x (R, n, d) of cache rows ``rows``, over the kept ones; no write."""
        pick = (lambda t: t) if rows is None else (lambda t: t[rows])  # noqa: E731
        q_step = pick(cache.written)[:, None] + torch.arange(x.shape[1], device=x.device)[None]
        kept = pick(cache.slot_step)
        k_step = torch.cat([kept, q_step], dim=1)
        valid = torch.cat([kept >= 0, torch.ones_like(q_step, dtype=torch.bool)], dim=1)
        bias = alibi_bias(self.slopes(x.device), q_step, k_step, cache.context_len, valid)
        x = x.to(cache.keys[0].dtype)
        ks, vs = [], []
        for b, kk, vv in zip(self.transformer.blocks, cache.keys, cache.values):
            x, k, v = block_step(b, x, bias, (pick(kk), pick(vv)))
            ks.append(k)
            vs.append(v)
        return self.transformer.ln_f(x), ks, vs

    @torch.no_grad()
    def commit(self, cache: ADCache, token: PendingToken | tuple) -> None:
        """Write n <= context_len tokens' keys and values into their rows' next slots, over the oldest."""
        rows, ks, vs = (token.rows, token.keys, token.values) if isinstance(token, PendingToken) else token
        if rows is None:
            rows = torch.arange(cache.written.shape[0], device=cache.written.device)
        n = ks[0].shape[2]
        if n > cache.context_len:
            raise ConfigError(f"commit writes at most context_len={cache.context_len} tokens at once, got {n}")
        steps = cache.written[rows, None] + torch.arange(n, device=rows.device)[None]  # (R, n)
        slot = steps % cache.context_len
        for kk, vv, k, v in zip(cache.keys, cache.values, ks, vs):
            kk[rows[:, None], :, slot] = k.transpose(1, 2)  # (R, n, H, hd) into (rows, :, slot)
            vv[rows[:, None], :, slot] = v.transpose(1, 2)
        cache.slot_step[rows[:, None], slot] = steps
        cache.written[rows] += n

    @torch.no_grad()
    def append(self, cache: ADCache, group: str, rows: torch.Tensor, obs: torch.Tensor, prev_act: torch.Tensor,
               prev_rew: torch.Tensor, episode_start: torch.Tensor) -> None:
        """Encode n tokens per row (a prompt) into the cache rows ``rows``, in chunks of at most context_len."""
        x = self.encoder.tokens(group, obs, prev_act, prev_rew, episode_start)
        for i in range(0, x.shape[1], self.cfg.context_len):
            _, ks, vs = self._extend(cache, rows, x[:, i:i + self.cfg.context_len])
            self.commit(cache, (rows, ks, vs))

    @torch.no_grad()
    def act_cached(self, group: str, cache: ADCache, rows: torch.Tensor | None, obs: torch.Tensor,
                   prev_act: torch.Tensor, prev_rew: torch.Tensor, episode_start: torch.Tensor,
                   noise: torch.Tensor | None = None, generator: torch.Generator | None = None,
                   steps: int | None = None) -> tuple[torch.Tensor, PendingToken]:
        """Actions (R, a) for the next token of the cache rows ``rows`` (None: all), and the token, not written:
        ``commit`` it once its step is taken, so acting again before that (resampling) changes nothing."""
        x = self.encoder.tokens(group, obs[:, None], prev_act[:, None], prev_rew[:, None], episode_start[:, None])
        h, ks, vs = self._extend(cache, rows, x)
        a = self.head[group].sample(h[:, 0], steps or self.cfg.flow_steps, noise=noise, generator=generator)
        return a, PendingToken(rows, ks, vs)


class ADState(ContextState):
    """The AD agent's inference state: each env row is one chronological stream kept as the KV cache (a step is
    one token per block over at most ``context_len`` kept ones). ``act`` attends with the step's token and holds
    its keys and values, ``observe`` writes them: acting twice before observing (resampling) changes nothing.
    Offline, the prompt is encoded once as a prefix and the agent's own transitions are appended after it, as in
    Vintix I (REFERENCE.md §5.3): an AD model has no query slot, only a stream to continue. The prompt's first
    token, tokens whose ``step_nums`` is 0 and the first own token after a reset or prompt get the padding."""

    context_grows = False  # the agent's own context stays the prompt: the stream is here

    def __init__(self, model: ADModel, group: str, rows: int, act_dim: int, device: torch.device):
        super().__init__(model, group, device)
        self.cache = model.new_cache(rows, device, torch.bfloat16 if device.type == "cuda" else torch.float32)
        self.prev_act = np.zeros((rows, act_dim), np.float32)
        self.prev_rew = np.zeros(rows, np.float32)
        self.start = np.ones(rows, bool)  # the next token is an episode's first
        self._pending: PendingToken | None = None

    def prompt(self, rows: np.ndarray, obs: np.ndarray, act: np.ndarray, rew: np.ndarray, starts: np.ndarray) -> None:
        """Encode prompts of one length for ``rows``: obs, actions, rewards, episode starts (the first always one)."""
        prev_act, prev_rew = (np.concatenate([np.zeros_like(x[:, :1]), x[:, :-1]], axis=1) for x in (act, rew))
        starts = starts.copy()
        starts[:, 0] = True
        t = self._t
        self.model.append(self.cache, self.group, t(rows), t(obs), t(prev_act), t(prev_rew), t(starts))

    def act(self, rows: np.ndarray, query: np.ndarray, context: tuple[np.ndarray, ...], noise: torch.Tensor,
            steps: int) -> torch.Tensor:
        every = len(rows) == len(self.start)
        t = self._t
        a, self._pending = self.model.act_cached(self.group, self.cache, None if every else t(rows), t(query),
                                                 t(self.prev_act[rows]), t(self.prev_rew[rows]),
                                                 t(self.start[rows]), noise=noise, steps=steps)
        return a

    def observe(self, mask: np.ndarray, query: np.ndarray, actions: np.ndarray, rewards: np.ndarray,
                dones: np.ndarray, grows: bool) -> None:
        """Write the acted tokens of the rows in ``mask``; note their action, scaled reward and episode end."""
        if self._pending is not None and mask.any():
            self.model.commit(self.cache, self._pending)
        self._pending = None
        self.prev_act[mask], self.prev_rew[mask], self.start[mask] = actions[mask], rewards[mask], dones[mask]
