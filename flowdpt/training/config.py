"""Training configuration: typed dataclasses, loadable from YAML, every field with a working default."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, is_dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from ..errors import ConfigError, FlowDPTError
from ..model.config import ModelConfig


@dataclass
class DataConfig:
    root: str = "data"                # the dataset folder (flowdpt collect's --out)
    tasks: str | None = None          # comma-separated globs; None: every training task in root
    weights: Any = "volume"           # volume | task | domain | {task glob: weight}
    domain_share: dict[str, float] | None = None  # with weights: domain, relative shares (default 1 each)
    independent_query: float = 0.0    # share of queries drawn anywhere in the history, not at the window's end
    context_query: float = 0.0        # share of queries drawn from the window's own context (retrieval)
    nearest_windows: float = 0.0      # share of samples whose context is the query's nearest span transitions
    nearest_span: int = 4             # ... retrieved from a span of this many windows (context_len each)
    nearest_domains: list[str] | None = None  # ... only for tasks of these domains (None: every domain)
    late_windows: float = 0.0         # share of windows from the last late_fraction of the history (near-demonstrator)
    late_fraction: float = 0.1        # ... the history's last share that counts as late
    # task augmentation: share of samples seen through a random orthogonal map of the normalised observations and a
    # signed permutation of the actions (the query alone no longer names the policy); off by default: at 0.5 it took
    # Kinetix's held-out own-prompt score from 0.00 to 0.50 (cpu-kinetix ships it); no gain on ControlGym, CityLearn
    augment: float = 0.0
    augment_domains: list[str] | None = None  # ... only for tasks of these domains (None: every domain)
    distinct_queries: bool = False    # layout cached: each query copy its own query state and target
    obs_norm: str = "task"            # task (the authors') | group | none
    num_workers: int = 0              # DataLoader worker processes (0: samples drawn in the training process)
    samples_per_epoch: int | None = None  # samples per epoch (None: one per transition of the training tasks)
    preload: bool | None = None       # None: in RAM when the dataset is under 2 GB


@dataclass
class OptimConfig:
    lr: float = 5e-5                  # AdamW peak learning rate (the authors')
    betas: tuple[float, float] = (0.9, 0.99)  # AdamW betas
    weight_decay: float = 1e-4        # on Linear weights only (configure_optimizer)
    clip_grad: float = 2.5            # gradient norm clip
    warmup_ratio: float = 0.006       # linear warmup over this share of the steps, then cosine
    min_lr_ratio: float = 0.0         # the cosine ends at this share of lr


@dataclass
class TrainConfig:
    model: ModelConfig = field(default_factory=ModelConfig)  # the architecture and its layout (model/config.py)
    data: DataConfig = field(default_factory=DataConfig)     # what a training sample is
    optim: OptimConfig = field(default_factory=OptimConfig)  # the optimizer and its schedule
    batch_size: int = 8               # per process
    steps: int = 1000                 # optimizer updates in total
    seed: int = 5                     # samples, initial weights and flow noise (rank r: seed * 1000 + r)
    out_dir: str = "runs/flowdpt"     # the run folder: checkpoints/, metrics.jsonl, train_config.json
    save_every: int = 500             # steps between checkpoints (and the last step)
    keep_checkpoints: int = 2         # the newest checkpoints kept; older ones are removed
    log_every: int = 10               # steps between rows of metrics.jsonl
    device: str = "auto"              # auto | cpu | cuda | cuda:N
    precision: str = "auto"           # auto (bf16 autocast on CUDA, fp32 on CPU) | fp32 | bf16
    threads: int = 0                  # CPU threads for torch (0: leave torch's default)
    tensorboard: bool = False         # also write TensorBoard events (the tensorboard extra)
    compile: bool = False             # torch.compile the model (GPUs; slower to start)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        return _build(cls, d)

    @classmethod
    def from_yaml(cls, path: str | Path) -> "TrainConfig":
        """A YAML file, or the name of a shipped config (``tiny``, ``paper``)."""
        p = Path(path)
        if p.exists():
            text = p.read_text()
        elif p.suffix == "" and p.name in shipped_configs():
            text = resources.files("flowdpt.configs").joinpath(f"{p.name}.yaml").read_text()
        else:
            raise FileNotFoundError(f"config {str(path)!r} not found (shipped configs: {', '.join(shipped_configs())})")
        return cls.from_dict(parse_yaml(text, str(path)) or {})


def parse_yaml(text: str, where: str) -> Any:
    """YAML text, or one error line that says where it stops being YAML."""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise FlowDPTError(f"{where}: not valid YAML{at} ({getattr(e, 'problem', None) or e})") from None


def shipped_configs() -> list[str]:
    return sorted(f.name[:-5] for f in resources.files("flowdpt.configs").iterdir() if f.name.endswith(".yaml"))


def _build(cls, d: dict[str, Any]):
    """Dataclass from a nested dict; unknown keys are an error naming the key and the section."""
    known = {f.name: f for f in fields(cls)}
    bad = set(d) - set(known)
    if bad:
        raise ConfigError(f"unknown {cls.__name__} field(s): {sorted(bad)}; expected some of {sorted(known)}")
    kw = {}
    for k, v in d.items():
        default = known[k].default_factory() if callable(known[k].default_factory) else None
        if is_dataclass(default) and isinstance(v, dict):
            v = ModelConfig.from_dict(v) if isinstance(default, ModelConfig) else _build(type(default), v)
        elif isinstance(v, list) and k == "betas":
            v = tuple(v)
        kw[k] = v
    return cls(**kw)
