"""ADModel, top to bottom: the Algorithm Distillation baseline (``layout: ad``), Vintix I's model (REFERENCE.md
§5) built from flowdpt's modules.

A learning history is read in order, one token per step t:

    token_t = cat(obs_emb(o_t), act_emb(a_{t-1}), rew_emb(r_{t-1}))

At an episode's first step (step_num == 0) the previous action and reward belong to another episode, so their
embeddings are replaced by learned padding vectors (Vintix I's rule). The causal transformer predicts the
action the history actually took, a_t, at every position: no query token, no demonstrator relabelling.

Positions enter as ALiBi biases (Vintix I's choice), -slope_h * (i - j) added to the attention logits. Each
token attends to itself and the ``context_len - 1`` tokens before it. A training window holds exactly
``context_len`` tokens, so there this is the plain causal mask; online, the KV cache keeps the last
``context_len`` tokens of the stream, which is the same banded mask over the whole stream. ALiBi depends on
distances only, so the cache is a ring buffer that stores each slot's step index and never rolls. As in
Vintix I's rolling cache, a deep layer's keys still carry what slid out of the window below it.

Encoders, blocks' weights and heads are the DPT model's modules (same names): the comparison with DPT isolates
the sequence (chronological stream vs query + context), not the parts.
"""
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
from .flowdpt import Block, ContextState, Encoder, GroupedModel, loss_outputs, module_key, tensor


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
    """Additive attention bias (B, H, n, m) for queries at steps q_step (B, n) over keys at k_step (B, m):
    -slope * distance where 0 <= distance < window (and the key slot is valid), -inf elsewhere."""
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
    """The DPT model's per-group encoders, with learned padding for the previous action's and reward's
    embeddings at episode starts in place of BOS (a stream has no query to set apart)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        del self.bos
        self.act_pad = nn.Parameter(torch.randn(cfg.act_emb))
        self.rew_pad = nn.Parameter(torch.randn(cfg.rew_emb))

    def tokens(self, group: str, obs: torch.Tensor, prev_act: torch.Tensor, prev_rew: torch.Tensor,
               episode_start: torch.Tensor) -> torch.Tensor:
        """(B, T, d) from obs (B, T, o), the previous step's action (B, T, a) and reward (B, T), and the
        episode-start flags (B, T) that swap the last two for the padding."""
        k = module_key(group)
        start = episode_start.bool().unsqueeze(-1)
        o = self.obs_encoders[k](obs)
        a = torch.where(start, self.act_pad.to(o.dtype), self.acs_encoders[k](prev_act).to(o.dtype))
        r = torch.where(start, self.rew_pad.to(o.dtype), self.rews_encoders[k](prev_rew).to(o.dtype))
        return torch.cat([o, a, r], dim=-1)


# ---------------------------------------------------------------------------------------------- cache
@dataclass
class ADCache:
    """Per-block keys and values of the last ``context_len`` tokens of each row's stream, in a ring: the
    token of step s lives in slot s % context_len, and ``slot_step`` says which step each slot holds (-1:
    empty), which is all ALiBi needs."""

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

    def num_params(self, exclude_groups: bool = False) -> int:
        if exclude_groups:
            pads = self.encoder.act_pad.numel() + self.encoder.rew_pad.numel()
            return sum(p.numel() for p in self.transformer.parameters()) + pads
        return sum(p.numel() for p in self.parameters())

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
        """Hidden states (B, T, d) of a batch of WindowBatch-like groups: each group's rows through its own
        encoders, the blocks once over the whole batch (rows keep the batch's group order)."""
        return self._stream(torch.cat([self.encoder.tokens(g.group, g.observations, g.prev_actions, g.prev_rewards,
                                                           g.episode_start) for g in batch], dim=0))

    def loss(self, batch: Sequence) -> dict[str, torch.Tensor]:
        """Training loss: the head's loss for the taken action at every position, averaged over positions,
        then samples. ``loss_query_only`` is position 0's (a token that sees nothing before it), ``loss_last``
        the last position's (a full context), as in the DPT layouts."""
        h = self.hidden(batch)
        losses, start = [], 0
        for g in batch:
            n = len(g)
            losses.append(self.head[g.group].loss(h[start:start + n], g.target_actions.to(h.dtype)))  # (n, T)
            start += n
        per_pos = torch.cat(losses, dim=0)
        return loss_outputs(per_pos)

    @torch.no_grad()
    def act(self, group: str, obs: torch.Tensor, prev_act: torch.Tensor, prev_rew: torch.Tensor,
            episode_start: torch.Tensor, noise: torch.Tensor | None = None,
            generator: torch.Generator | None = None, steps: int | None = None) -> torch.Tensor:
        """Actions (B, a) at the last step of whole streams (B, T, ...), recomputing everything: what the
        cache must equal. Streams longer than context_len see it through the banded mask."""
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
        """n new tokens x (R, n, d) of the cache rows ``rows`` (None: every row) through every block, over
        the kept tokens and each other; nothing is written. Returns (hidden (R, n, d), keys, values)."""
        pick = (lambda t: t) if rows is None else (lambda t: t[rows])  # noqa: E731
        n = x.shape[1]
        q_step = pick(cache.written)[:, None] + torch.arange(n, device=x.device)[None]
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
        """Write n <= context_len tokens' keys and values (per block (R, H, n, hd)) into their rows' next
        slots, overwriting the oldest: one token per block per step, nothing rolled or recomputed."""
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
        """Encode a stretch of n tokens per row (a prompt) into the cache rows ``rows``, in chunks of at most
        context_len tokens (a chunk's tokens see the kept ones and each other, as in the stream)."""
        x = self.encoder.tokens(group, obs, prev_act, prev_rew, episode_start)
        for i in range(0, x.shape[1], self.cfg.context_len):
            _, ks, vs = self._extend(cache, rows, x[:, i:i + self.cfg.context_len])
            self.commit(cache, (rows, ks, vs))

    @torch.no_grad()
    def act_cached(self, group: str, cache: ADCache, rows: torch.Tensor | None, obs: torch.Tensor,
                   prev_act: torch.Tensor, prev_rew: torch.Tensor, episode_start: torch.Tensor,
                   noise: torch.Tensor | None = None, generator: torch.Generator | None = None,
                   steps: int | None = None) -> tuple[torch.Tensor, PendingToken]:
        """Actions (R, a) for the next token of the cache rows ``rows`` (None: every row), from the token's
        inputs (R, ...): one token per block over the kept ones. The token is returned, not written:
        ``commit`` it once its step is taken, so acting again before that (resampling) changes nothing."""
        x = self.encoder.tokens(group, obs[:, None], prev_act[:, None], prev_rew[:, None], episode_start[:, None])
        h, ks, vs = self._extend(cache, rows, x)
        a = self.head[group].sample(h[:, 0], steps or self.cfg.flow_steps, noise=noise, generator=generator)
        return a, PendingToken(rows, ks, vs)


class ADState(ContextState):
    """The AD agent's inference state: each env row is one chronological stream kept as the model's KV cache,
    so an online step costs one token per block over at most ``context_len`` kept tokens, whatever the step
    count. ``act`` builds the step's token (the observation, the previous action and reward, or the padding at
    an episode's first step), attends with it and holds its keys and values; ``observe`` writes them and notes
    the action, reward and whether the episode ended. So acting twice before observing (resampling one state,
    as the belief analysis does) changes nothing.

    Offline, the prompt is encoded once as a chronological prefix and, as in Vintix I (REFERENCE.md §5.3), the
    agent's own transitions are then appended after it, sliding the prompt out of the window as they come: an
    AD model has no query slot that could act from a fixed context, only a stream to continue. An offline job
    with an empty prompt is therefore the online one. The prompt's first token, whose previous step is
    unknown, and any token whose ``step_nums`` entry is 0 get the padding; a prompt without ``step_nums`` has
    no episode starts but its first. After a reset or a prompt the env starts an episode, so the first own
    token is padded too. The agent's own context stays the prompt (``context_grows`` False): the stream is
    here."""

    context_grows = False

    def __init__(self, model: ADModel, group: str, rows: int, act_dim: int, device: torch.device):
        super().__init__(model, group, device)
        self.cache = model.new_cache(rows, device, torch.bfloat16 if device.type == "cuda" else torch.float32)
        self.prev_act = np.zeros((rows, act_dim), np.float32)
        self.prev_rew = np.zeros(rows, np.float32)
        self.start = np.ones(rows, bool)  # the next token is an episode's first
        self._pending: PendingToken | None = None

    def _t(self, a: np.ndarray) -> torch.Tensor:
        return tensor(a, self.device)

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
        """Write the acted tokens of the rows in ``mask`` and note their action, scaled reward and episode
        end (offline too: the stream continues after its prompt)."""
        if self._pending is not None and mask.any():
            self.model.commit(self.cache, self._pending)
        self._pending = None
        self.prev_act[mask], self.prev_rew[mask], self.start[mask] = actions[mask], rewards[mask], dones[mask]
