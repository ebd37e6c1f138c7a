"""Model configuration: a typed dataclass with presets. ``paper`` is the Vintix II model; ``tiny`` fits a laptop."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

from ..errors import ConfigError


@dataclass
class ModelConfig:
    n_layers: int = 4               # transformer blocks
    n_heads: int = 4                # attention heads per block
    d_model: int = 128              # must equal obs_emb + act_emb + rew_emb
    d_ff: int = 512                 # MLP hidden width
    obs_emb: int = 63               # observation share of a token
    act_emb: int = 63               # action share of a token
    rew_emb: int = 2                # reward share of a token
    context_len: int = 256          # context transitions L; a sequence is [BOS, query, L context tokens]
    qk_norm: bool = True            # LayerNorm on each head's queries and keys (the authors')
    bias: bool = True               # biases in the transformer's Linear layers
    dropout: float = 0.0            # attention, residual and MLP dropout while training
    head: str = "flow"              # "flow" (rectified flow, the paper) or "gaussian" (the ablation)
    layout: str = "paper"           # "paper", "cached" (model/cached.py) or "ad" (the AD baseline, model/ad.py)
    cached_queries: int = 32        # layout cached: query copies per training sequence (context prefixes)
    flow_steps: int = 32            # Heun steps M at inference
    fourier_min: float = 1.0        # lowest initial frequency of the flow time embedding
    fourier_max: float = 1000.0     # highest initial frequency of the flow time embedding
    # group name -> [obs_dim, action_dim]; filled from the dataset when training starts
    groups: dict[str, list[int]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.obs_emb + self.act_emb + self.rew_emb != self.d_model:
            raise ConfigError(f"obs_emb + act_emb + rew_emb must equal d_model: "
                              f"{self.obs_emb} + {self.act_emb} + {self.rew_emb} != {self.d_model}")
        if self.d_model % self.n_heads:
            raise ConfigError(f"d_model {self.d_model} is not divisible by n_heads {self.n_heads}")
        if self.head not in ("flow", "gaussian"):
            raise ConfigError(f"head must be 'flow' or 'gaussian', got {self.head!r}")
        if self.layout not in ("paper", "cached", "ad"):
            raise ConfigError(f"layout must be 'paper', 'cached' or 'ad', got {self.layout!r}")
        if self.cached_queries < 2:
            raise ConfigError(f"cached_queries must be >= 2 (the empty and the full context), "
                              f"got {self.cached_queries}")
        if self.d_model % 2:
            raise ConfigError("d_model must be even (the Fourier time embedding has d_model/2 frequencies)")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ModelConfig":
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ConfigError(f"unknown model config field(s): {sorted(unknown)}")
        return cls(**d)


PRESETS: dict[str, dict[str, Any]] = {
    # Vintix II (paper appendix B; the authors' train_config.yaml)
    "paper": dict(n_layers=16, n_heads=24, d_model=1536, d_ff=6144, obs_emb=767, act_emb=767, rew_emb=2,
                  context_len=4096),
    # a mid-size model for benchmarks and small GPUs
    "small": dict(n_layers=8, n_heads=8, d_model=512, d_ff=2048, obs_emb=255, act_emb=255, rew_emb=2,
                  context_len=1024),
    # fits a 2-core CPU: the demo and the tests
    "tiny": dict(n_layers=4, n_heads=4, d_model=128, d_ff=512, obs_emb=63, act_emb=63, rew_emb=2,
                 context_len=256),
}


def preset(name: str, **overrides: Any) -> ModelConfig:
    if name not in PRESETS:
        raise ConfigError(f"unknown model preset {name!r}; expected one of {', '.join(PRESETS)}")
    return ModelConfig(**{**PRESETS[name], **overrides})
