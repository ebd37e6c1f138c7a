"""FlowDPT: encoders, transformer backbone, flow-matching heads and the Heun decoder, in two layouts: the
paper's (flowdpt.py) and the cached-context one (cached.py)."""
from .cached import CachedFlowDPT
from .config import PRESETS, ModelConfig, preset
from .flowdpt import FlowDPT
from .ode import heun


def build_model(cfg: ModelConfig) -> FlowDPT | CachedFlowDPT:
    """The model of ``cfg.layout``."""
    return CachedFlowDPT(cfg) if cfg.layout == "cached" else FlowDPT(cfg)


__all__ = ["FlowDPT", "CachedFlowDPT", "ModelConfig", "PRESETS", "build_model", "preset", "heun"]
