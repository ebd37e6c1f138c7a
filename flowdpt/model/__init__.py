"""FlowDPT: encoders, transformer backbone, flow-matching heads and the Heun decoder."""
from .config import PRESETS, ModelConfig, preset
from .flowdpt import FlowDPT
from .ode import heun

__all__ = ["FlowDPT", "ModelConfig", "PRESETS", "preset", "heun"]
