"""Training: configs, the loop, checkpoints."""
from .checkpoint import load_checkpoint, resolve_checkpoint, save_checkpoint
from .config import DataConfig, OptimConfig, TrainConfig
from .trainer import Trainer, configure_optimizer, train, warmup_cosine

__all__ = ["TrainConfig", "DataConfig", "OptimConfig", "Trainer", "train", "configure_optimizer", "warmup_cosine",
           "load_checkpoint", "resolve_checkpoint", "save_checkpoint"]
