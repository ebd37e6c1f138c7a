"""FlowDPT, top to bottom: per-group encoders -> causal transformer (no positional encoding) -> per-group
flow-matching head. Module and parameter names follow the authors' checkpoint layout (REFERENCE.md §8).

Sequence for one sample: [BOS, query, context_1 .. context_L], token = cat(obs_emb, act_emb, rew_emb), the
query token = cat(obs_emb(query), 0). Every position after BOS predicts the query's demonstrator action."""
from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.data import Dataset

from ..data.sampler import DPTDataset, collate_groups
from ..errors import ConfigError
from . import cpu_decode
from .config import ModelConfig
from .ode import grid, heun


def module_key(group: str) -> str:
    """ModuleDict keys may not contain '.'; group names may."""
    return group.replace(".", "_")


def _norm(m: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """A LayerNorm (or Identity) as one functional call: on a CPU, at one query token, the module call's
    overhead costs more than the op, and a block makes a dozen of them."""
    return F.layer_norm(x, m.normalized_shape, m.weight, m.bias, m.eps) if isinstance(m, nn.LayerNorm) else x


# --------------------------------------------------------------------------------------------- encoders
class MLPEncoder(nn.Module):
    """Linear -> LeakyReLU -> LayerNorm -> Linear -> LeakyReLU -> LayerNorm."""

    def __init__(self, d_in: int, d_out: int):
        super().__init__()
        self.layers = nn.Sequential(nn.Linear(d_in, d_out), nn.LeakyReLU(), nn.LayerNorm(d_out),
                                    nn.Linear(d_out, d_out), nn.LeakyReLU(), nn.LayerNorm(d_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # the Sequential's layers as functional calls: at one row (acting) six module calls cost more than the ops
        l0, act, n0, l1, _, n1 = self.layers
        x = _norm(n0, F.leaky_relu(F.linear(x, l0.weight, l0.bias), act.negative_slope))
        return _norm(n1, F.leaky_relu(F.linear(x, l1.weight, l1.bias), act.negative_slope))


class RewardEncoder(nn.Module):
    def __init__(self, d_out: int):
        super().__init__()
        self.layers = nn.Sequential(nn.Linear(1, d_out), nn.LeakyReLU())

    def forward(self, r: torch.Tensor) -> torch.Tensor:
        return self.layers(r.unsqueeze(-1))


class Encoder(nn.Module):
    """Per-group observation/action/reward encoders and the learned BOS token."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.obs_encoders, self.acs_encoders, self.rews_encoders = nn.ModuleDict(), nn.ModuleDict(), nn.ModuleDict()
        self.bos = nn.Parameter(torch.randn(1, cfg.d_model))
        for g, (obs_dim, act_dim) in cfg.groups.items():
            self.add_group(g, obs_dim, act_dim)

    def add_group(self, group: str, obs_dim: int, act_dim: int) -> None:
        k = module_key(group)
        self.obs_encoders[k] = MLPEncoder(obs_dim, self.cfg.obs_emb)
        self.acs_encoders[k] = MLPEncoder(act_dim, self.cfg.act_emb)
        self.rews_encoders[k] = RewardEncoder(self.cfg.rew_emb)

    def forward(self, group: str, query_obs: torch.Tensor, ctx_obs: torch.Tensor, ctx_act: torch.Tensor,
                ctx_rew: torch.Tensor) -> torch.Tensor:
        """Tokens (B, 2 + L, d) for one group's rows: one encoder call per modality for all rows."""
        k = module_key(group)
        B, L = ctx_obs.shape[:2]
        # the query and the context observations go through the observation encoder in one call
        obs = self.obs_encoders[k](torch.cat([query_obs.unsqueeze(1), ctx_obs], dim=1))
        q = torch.cat([obs[:, :1], obs.new_zeros(B, 1, self.cfg.act_emb + self.cfg.rew_emb)], dim=-1)
        parts = [self.bos.to(q.dtype).expand(B, 1, -1), q]
        if L:
            parts.append(torch.cat([obs[:, 1:], self.acs_encoders[k](ctx_act), self.rews_encoders[k](ctx_rew)], -1))
        return torch.cat(parts, dim=1)


# ------------------------------------------------------------------------------------------ transformer
class CausalSelfAttention(nn.Module):
    """The projections of one block's attention; who attends to whom is the layout's (``Block.attend``)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.n_heads, self.head_dim = cfg.n_heads, cfg.d_model // cfg.n_heads
        self.in_proj = nn.Linear(cfg.d_model, 3 * cfg.d_model, bias=cfg.bias)
        self.out_proj = nn.Linear(cfg.d_model, cfg.d_model, bias=cfg.bias)
        self.q_norm = nn.LayerNorm(self.head_dim) if cfg.qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim) if cfg.qk_norm else nn.Identity()
        self.dropout = cfg.dropout

    def heads(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(q, k, v), each (B, H, T, hd), of x (B, T, d), with the q/k norms."""
        B, T, _ = x.shape
        q, k, v = F.linear(x, self.in_proj.weight, self.in_proj.bias).view(B, T, 3, self.n_heads,
                                                                            self.head_dim).unbind(2)
        return _norm(self.q_norm, q).transpose(1, 2), _norm(self.k_norm, k).transpose(1, 2), v.transpose(1, 2)

    def project(self, y: torch.Tensor) -> torch.Tensor:
        """The heads' output y (B, H, T, hd) back to (B, T, d)."""
        B, _, T, _ = y.shape
        return F.linear(y.transpose(1, 2).reshape(B, T, -1), self.out_proj.weight, self.out_proj.bias)


class MLP(nn.Module):
    """GPT-NeoX MLP: Linear -> exact GELU -> Linear."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.fc = nn.Linear(cfg.d_model, cfg.d_ff, bias=cfg.bias)
        self.proj = nn.Linear(cfg.d_ff, cfg.d_model, bias=cfg.bias)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        u = F.linear(F.gelu(F.linear(x, self.fc.weight, self.fc.bias)), self.proj.weight, self.proj.bias)
        return self.drop(u) if self.training else u


class Block(nn.Module):
    """Pre-LN block: x + Attn(LN1(x)), then x + MLP(LN2(x)). Every layout runs it as ``qkv`` (what a layout may
    keep), ``attend`` (its own mask) and ``finish``; ``forward`` is the paper's causal pass."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.d_model)
        self.attention = CausalSelfAttention(cfg)
        self.norm2 = nn.LayerNorm(cfg.d_model)
        self.mlp = MLP(cfg)
        self.drop = nn.Dropout(cfg.dropout)

    def qkv(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(q, k, v), each (B, H, T, hd), of LN1(x)."""
        return self.attention.heads(_norm(self.norm1, x))

    def attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None = None,
               causal: bool = False) -> torch.Tensor:
        """SDPA, with dropout while training; ``mask``: True (or an additive bias) where a query reads a key."""
        p = self.attention.dropout if self.training else 0.0
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=causal, dropout_p=p)

    def finish(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """The rest of the block after the attention output y (B, H, T, hd): out_proj, residual, MLP, residual."""
        a = self.attention.project(y)
        x = x + (self.drop(a) if self.training else a)
        return x + self.mlp(_norm(self.norm2, x))

    def forward(self, x: torch.Tensor, last_idx: torch.Tensor | None = None) -> torch.Tensor:
        """Causal attention over x (B, T, d). With ``last_idx`` (B,), only the row at last_idx[b] is computed
        (attending to keys 0..last_idx[b]): what decoding needs from the final block."""
        q, k, v = self.qkv(x)
        if last_idx is None:
            return self.finish(x, self.attend(q, k, v, causal=True))
        B, T = x.shape[:2]
        rows = torch.arange(B, device=x.device)
        mask = (torch.arange(T, device=x.device)[None, :] <= last_idx[:, None])[:, None, None, :]
        y = self.attend(q[rows, :, last_idx].unsqueeze(2), k, v, mask)  # (B, H, 1, hd)
        return self.finish(x[rows, last_idx].unsqueeze(1), y)


class Transformer(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))
        self.ln_f = nn.LayerNorm(cfg.d_model)
        self._init(cfg)

    def _init(self, cfg: ModelConfig) -> None:
        # The authors' scheme (transformer only): N(0, sqrt(2/(5d))) for Linear weights, zero biases, and
        # N(0, 1/sqrt(d)/n_layers) for the projections back into the residual stream.
        std = math.sqrt(2.0 / (5 * cfg.d_model))
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, 0.0, std)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        for b in self.blocks:
            nn.init.normal_(b.attention.out_proj.weight, 0.0, 1.0 / math.sqrt(cfg.d_model) / cfg.n_layers)
            nn.init.normal_(b.mlp.proj.weight, 0.0, 1.0 / math.sqrt(cfg.d_model) / cfg.n_layers)

    def forward(self, x: torch.Tensor, last_idx: torch.Tensor | None = None) -> torch.Tensor:
        """Hidden states (B, T, d); with ``last_idx`` only the rows at last_idx (B, 1, d), in the final block."""
        n = len(self.blocks)
        for i, b in enumerate(self.blocks):
            x = b(x, last_idx if i == n - 1 else None)
        return self.ln_f(x)


# ------------------------------------------------------------------------------------------------ heads
class TimeFourier(nn.Module):
    """[sin(t f), cos(t f)] with learnable f, initialised log-spaced on [f_min, f_max]."""

    def __init__(self, dim: int, f_min: float, f_max: float):
        super().__init__()
        self.freqs = nn.Parameter(f_min * (f_max / f_min) ** torch.linspace(0, 1, dim // 2))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        tf = t * self.freqs.to(t.dtype)
        return torch.cat([torch.sin(tf), torch.cos(tf)], dim=-1)


class FlowHead(nn.Module):
    """Velocity field v(h, x_t, t) = MLP(LeakyReLU(cat(Linear(h), Linear(x_t), Fourier(t))))."""

    def __init__(self, cfg: ModelConfig, act_dim: int):
        super().__init__()
        d = cfg.d_model
        self.act_dim = act_dim
        self.trans_emb = nn.Linear(d, d)
        self.noise_emb = nn.Linear(act_dim, d)
        self.time_emb = TimeFourier(d, cfg.fourier_min, cfg.fourier_max)
        self.layers = nn.Sequential(nn.LeakyReLU(), nn.Linear(3 * d, d), nn.LeakyReLU(), nn.Linear(d, d),
                                    nn.LeakyReLU(), nn.Linear(d, act_dim))

    def velocity(self, hc: torch.Tensor, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``hc`` is trans_emb(h), computed once per action rather than at every solver evaluation."""
        return self.layers(torch.cat([hc, self.noise_emb(x), self.time_emb(t)], dim=-1))

    def loss(self, h: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Rectified-flow loss per row of h (..., d) against target (..., a): ||v - (a* - x0)||^2 averaged
        over action dims, for x_t = (1 - t) x0 + t a*, x0 ~ N(0, I), t ~ U[0, 1)."""
        x0 = torch.randn_like(target)
        t = torch.rand(*target.shape[:-1], 1, device=target.device, dtype=target.dtype)
        xt = (1 - t) * x0 + t * target
        v = self.velocity(self.trans_emb(h), xt, t)
        return (v.float() - (target - x0).float()).pow(2).mean(-1)

    def sample(self, h: torch.Tensor, steps: int, noise: torch.Tensor | None = None,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """Actions for h (N, d): Heun from x0 ~ N(0, I) (or ``noise``). The first layer's weight splits in three
        slices: the hc one applied once per action, the time one once per grid time, the x one at each of the 2 x
        steps evaluations (a few small matmuls each: on a CPU, per-op overhead, not FLOPs, is the cost)."""
        hc = self.trans_emb(h)
        x0 = noise if noise is not None else torch.randn(h.shape[0], self.act_dim, device=h.device,
                                                           dtype=h.dtype, generator=generator)
        relu, first, mid, last = self.layers[0], self.layers[1], self.layers[3], self.layers[5]
        d, w = hc.shape[-1], first.weight
        ts = torch.tensor(grid(steps), device=h.device, dtype=hc.dtype)[:, None]
        t_part = F.linear(relu(self.time_emb(ts)), w[:, 2 * d:])  # (steps + 1, d)
        fixed = F.linear(relu(hc), w[:, :d], first.bias)[None] + t_part[:, None]  # (steps + 1, N, d)
        ws = (self.noise_emb.weight, self.noise_emb.bias, w[:, d:2 * d], mid.weight, mid.bias, last.weight, last.bias)
        return heun_flow(x0, fixed, ws, relu.negative_slope, steps)


def heun_flow(x0: torch.Tensor, fixed: torch.Tensor, ws: Sequence[torch.Tensor], slope: float,
              steps: int) -> torch.Tensor:
    """``FlowHead.sample``'s Heun loop, v(x, k) = last(lrelu(mid(lrelu(x-part(lrelu(noise_emb(x))) + fixed[k]))));
    compiled (cpu_decode.py) at a few float32 rows on a CPU without autograd, else torch ops."""
    if fixed.device.type == "cpu" and fixed.dtype == torch.float32 and not torch.is_grad_enabled() \
            and fixed.shape[1] <= cpu_decode.MAX_ROWS and cpu_decode.kernel() is not None:
        weights = [cpu_decode.contiguous(t.detach().numpy().T) for t in ws]
        return torch.from_numpy(cpu_decode.heun_flow(x0.float().numpy(), fixed.numpy(), weights, slope, steps))
    per_time = fixed.unbind(0)
    w_x, b_x, w_xt, w_mid, b_mid, w_last, b_last = (t if t.dim() == 1 else t.t() for t in ws)
    # one fused op per layer (addmm with the bias, LeakyReLU in place): at a few rows the cost is the op count
    def field(x: torch.Tensor, k: int) -> torch.Tensor:
        u = F.leaky_relu_(torch.addmm(b_x, x, w_x), slope)
        u = F.leaky_relu_(torch.addmm(per_time[k], u, w_xt), slope)
        return torch.addmm(b_last, F.leaky_relu_(torch.addmm(b_mid, u, w_mid), slope), w_last)

    return heun(field, x0.to(fixed.dtype), steps, grid_index=True)


class GaussianHead(nn.Module):
    """The ablation's head: a diagonal Gaussian (mean, log-std) trained by negative log-likelihood."""

    def __init__(self, cfg: ModelConfig, act_dim: int):
        super().__init__()
        d = cfg.d_model
        self.act_dim = act_dim
        self.layers = nn.Sequential(nn.Linear(d, d), nn.LeakyReLU(), nn.Linear(d, d), nn.LeakyReLU(),
                                    nn.Linear(d, 2 * act_dim))

    def dist(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.layers(h).float().chunk(2, dim=-1)
        return mean, log_std.clamp(-7.0, 3.0)

    def loss(self, h: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        mean, log_std = self.dist(h)
        z = (target.float() - mean) / log_std.exp()
        return (0.5 * z.pow(2) + log_std + 0.5 * math.log(2 * math.pi)).mean(-1)

    def sample(self, h: torch.Tensor, steps: int = 0, noise: torch.Tensor | None = None,
               generator: torch.Generator | None = None) -> torch.Tensor:
        mean, log_std = self.dist(h)
        eps = noise if noise is not None else torch.randn(mean.shape, device=h.device, generator=generator)
        return mean + log_std.exp() * eps.float()


class Head(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.acs_decoders = nn.ModuleDict()
        for g, (_, act_dim) in cfg.groups.items():
            self.add_group(g, act_dim)

    def add_group(self, group: str, act_dim: int) -> None:
        cls = FlowHead if self.cfg.head == "flow" else GaussianHead
        self.acs_decoders[module_key(group)] = cls(self.cfg, act_dim)

    def __getitem__(self, group: str) -> nn.Module:
        return self.acs_decoders[module_key(group)]


# ------------------------------------------------------------------------------------------------ model
def loss_outputs(per_pos: torch.Tensor, positions: torch.Tensor | None = None,
                 width: int = 0) -> dict[str, torch.Tensor]:
    """A training forward's outputs from the loss at every trained position (N, P): the mean to optimise and,
    detached for the logs, the first position's (query alone), the last's, per sample and per position (the
    context-use curve; with ``positions``, the context sizes of the columns, (N, width) with NaN elsewhere)."""
    per_position = per_pos.detach()
    if positions is not None:
        per_position = per_pos.new_full((per_pos.shape[0], width), float("nan"))
        per_position[:, positions] = per_pos.detach()
    return {"loss": per_pos.mean(), "loss_query_only": per_pos[:, 0].mean().detach(),
            "loss_last": per_pos[:, -1].mean().detach(), "per_sample": per_pos.mean(1).detach(),
            "per_position": per_position}


class GroupedModel(nn.Module):
    """What every layout shares: per-group encoders and heads around one transformer, and one interface. Training:
    ``training_data`` (dataset and collate function), ``tokens_per_sequence``, ``loss(batch)`` (``forward``, so DDP
    wraps it). Acting: ``new_state``, the inference state whose ``prompt``, ``act`` and ``observe`` the agent calls."""

    encoder_class: type[Encoder] = Encoder  # how the layout turns transitions into tokens
    reads_nearest_prompt = True  # the agent may show it the prompt transitions nearest each observation
    has_query = True  # a sample is a query and its context (which another task's context can replace)

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = self.encoder_class(cfg)
        self.transformer = Transformer(cfg)  # the same blocks, ln_f and init in every layout
        self.head = Head(cfg)

    # ------------------------------------------------------------------------------------------ training
    @classmethod
    def check_data(cls, data: Any) -> None:
        """Refuse the data options this layout cannot train with (one line naming the field)."""
        if data.distinct_queries:
            raise ConfigError(f"data.distinct_queries needs model.layout: cached (the {cls.layout!r} layout "
                              f"has one query slot per sequence)")

    @classmethod
    def training_data(cls, cfg: ModelConfig, data: Any, **common: Any) -> tuple[Dataset, Callable]:
        """The dataset of [query, context] samples and its collate function, for a ``DataConfig``."""
        cls.check_data(data)
        return DPTDataset(data.root, cfg.context_len, data.tasks, independent_query=data.independent_query,
                          context_query=data.context_query, nearest_windows=data.nearest_windows,
                          nearest_span=data.nearest_span, nearest_domains=data.nearest_domains,
                          queries=cls.queries_per_sequence(cfg, data), augment=data.augment,
                          augment_domains=data.augment_domains, **common), collate_groups

    @classmethod
    def queries_per_sequence(cls, cfg: ModelConfig, data: Any) -> int:
        return 1

    @classmethod
    def tokens_per_sequence(cls, cfg: ModelConfig) -> int:
        """BOS, the query and the context."""
        return cfg.context_len + 2

    def forward(self, batch: Sequence) -> dict[str, torch.Tensor]:
        return self.loss(batch)

    def loss(self, batch: Sequence) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def add_group(self, group: str, obs_dim: int, act_dim: int) -> None:
        self.cfg.groups[group] = [obs_dim, act_dim]
        self.encoder.add_group(group, obs_dim, act_dim)
        self.head.add_group(group, act_dim)

    def num_params(self, exclude_groups: bool = False) -> int:
        """``exclude_groups``: the transformer and the encoder's own parameters (BOS, or AD's padding) only."""
        if exclude_groups:
            own = self.encoder.parameters(recurse=False)
            return sum(p.numel() for p in self.transformer.parameters()) + sum(p.numel() for p in own)
        return sum(p.numel() for p in self.parameters())

    # ------------------------------------------------------------------------------------------ acting
    def new_state(self, group: str, rows: int, act_dim: int, device: torch.device,
                  recompute: bool = False) -> "ContextState":
        """The state of ``rows`` env rows of one group; ``recompute``: the context is rewritten at every action."""
        return ContextState(self, group, device)


class FlowDPT(GroupedModel):
    layout = "paper"

    def hidden(self, batch: Sequence, last_idx: torch.Tensor | None = None) -> torch.Tensor:
        """Each group's rows (GroupBatch-likes) through its encoders, then the transformer once over the batch."""
        tokens = torch.cat([self.encoder(g.group, g.query_observation, g.context_observations,
                                         g.context_actions, g.context_rewards) for g in batch], dim=0)
        return self.transformer(tokens, last_idx)

    def loss(self, batch: Sequence) -> dict[str, torch.Tensor]:
        """Training loss: the head's loss at every position after BOS, averaged over positions, then samples (a
        mean, not the authors' sum, so the learning rate does not scale with the batch size)."""
        h = self.hidden(batch)[:, 1:]  # drop BOS: (B, L + 1, d)
        losses, start = [], 0
        for g in batch:
            n = len(g.tasks) if hasattr(g, "tasks") else g.query_observation.shape[0]
            hg = h[start:start + n]
            target = g.target_action.to(hg.dtype).unsqueeze(1).expand(-1, hg.shape[1], -1)
            losses.append(self.head[g.group].loss(hg, target))  # (n, L + 1)
            start += n
        return loss_outputs(torch.cat(losses, dim=0))

    @torch.no_grad()
    def act(self, group: str, query_obs: torch.Tensor, ctx_obs: torch.Tensor, ctx_act: torch.Tensor,
            ctx_rew: torch.Tensor, ctx_len: torch.Tensor | None = None, noise: torch.Tensor | None = None,
            generator: torch.Generator | None = None, steps: int | None = None) -> torch.Tensor:
        """Actions (B, a) for one group's rows, decoded at each row's last real position: contexts are
        right-padded (safe under the causal mask) and ``ctx_len`` (B,) gives each row's true length."""
        B, L = ctx_obs.shape[:2]
        if ctx_len is None:
            ctx_len = torch.full((B,), L, dtype=torch.long, device=query_obs.device)
        h = self.transformer(self.encoder(group, query_obs, ctx_obs, ctx_act, ctx_rew), last_idx=ctx_len + 1)[:, 0]
        return self.head[group].sample(h, steps or self.cfg.flow_steps, noise=noise, generator=generator)

    @torch.no_grad()
    def act_all_positions(self, group: str, query_obs, ctx_obs, ctx_act, ctx_rew, steps: int | None = None,
                          generator: torch.Generator | None = None) -> torch.Tensor:
        """The authors' decode, the ODE at every position (benchmarks, and a check of decoding the last alone)."""
        h = self.transformer(self.encoder(group, query_obs, ctx_obs, ctx_act, ctx_rew))[:, 1:]
        B, T, d = h.shape
        out = self.head[group].sample(h.reshape(B * T, d), steps or self.cfg.flow_steps, generator=generator)
        return out.view(B, T, -1)


# ------------------------------------------------------------------------------------------- inference
class ContextState:
    """The paper layout's inference state: nothing is kept (every context token attends to the query), each
    action reads the agent's context (right-padded arrays) anew. The agent calls, for every layout:
    - ``prompt(rows, obs, act, rew, starts)``: the offline prompts of one length, written once at a reset;
    - ``act(rows, query, context, noise, steps)``: actions (R, a) of the env rows ``rows`` at normalised
      queries (R, o), ``context`` being the agent's (obs, act, rew, length) arrays over every row;
    - ``observe(mask, query, actions, rewards, dones, grows)``: the step's transitions (all rows, scaled
      rewards), once the agent has pushed them into its own context where ``grows`` (online)."""

    context_grows = True  # the agent keeps its FIFO context for this state to read

    def __init__(self, model: GroupedModel, group: str, device: torch.device):
        self.model, self.group, self.device = model, group, device

    def _t(self, a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a)).to(self.device)

    def prompt(self, rows: np.ndarray, obs: np.ndarray, act: np.ndarray, rew: np.ndarray, starts: np.ndarray) -> None:
        pass

    def act(self, rows: np.ndarray, query: np.ndarray, context: tuple[np.ndarray, ...], noise: torch.Tensor,
            steps: int) -> torch.Tensor:
        obs, act, rew, length = context
        n = int(length[rows].max())
        t = self._t
        return self.model.act(self.group, t(query), t(obs[rows, :n]), t(act[rows, :n]), t(rew[rows, :n]),
                              ctx_len=t(length[rows]), noise=noise, steps=steps)

    def observe(self, mask: np.ndarray, query: np.ndarray, actions: np.ndarray, rewards: np.ndarray,
                dones: np.ndarray, grows: bool) -> None:
        pass
