"""FlowDPT: encoders, transformer backbone, flow-matching heads and the Heun decoder, in two layouts: the
paper's (flowdpt.py) and the cached-context one (cached.py); and the Algorithm Distillation baseline on the
same modules (ad.py)."""
from .ad import ADModel
from .cached import CachedFlowDPT
from .config import PRESETS, ModelConfig, preset
from .flowdpt import FlowDPT
from .ode import heun


def build_model(cfg: ModelConfig) -> FlowDPT | CachedFlowDPT | ADModel:
    """The model of ``cfg.layout``."""
    return {"cached": CachedFlowDPT, "ad": ADModel}.get(cfg.layout, FlowDPT)(cfg)


__all__ = ["FlowDPT", "CachedFlowDPT", "ADModel", "ModelConfig", "PRESETS", "build_model", "preset", "heun"]
