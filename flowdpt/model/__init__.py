"""The models on one set of modules: FlowDPT in the paper's layout (flowdpt.py) and the cached one (cached.py), and
the AD baseline (ad.py); each layout is a class that owns its training data, its loss and its inference state."""
from .ad import ADModel
from .cached import CachedFlowDPT
from .config import PRESETS, ModelConfig, preset
from .flowdpt import FlowDPT, GroupedModel
from .ode import heun

LAYOUTS: dict[str, type[GroupedModel]] = {"paper": FlowDPT, "cached": CachedFlowDPT, "ad": ADModel}


def layout_class(name: str) -> type[GroupedModel]:
    """The model class of ``model.layout: name``."""
    return LAYOUTS[name]


def build_model(cfg: ModelConfig) -> GroupedModel:
    """The model of ``cfg.layout``."""
    return layout_class(cfg.layout)(cfg)


__all__ = ["FlowDPT", "CachedFlowDPT", "ADModel", "GroupedModel", "LAYOUTS", "ModelConfig", "PRESETS",
           "build_model", "layout_class", "preset", "heun"]
