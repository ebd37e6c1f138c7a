"""Reproduction recipes: which suites, how much data, which model, how long, and how it is evaluated. A recipe
is a typed dataclass loaded from YAML (``configs/recipes/<name>.yaml`` or a path) whose every field has a working
default, so a recipe names only what it changes; ``base: <recipe>`` starts it from another, merged key by key."""
from __future__ import annotations

import copy
from dataclasses import asdict, dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any, Iterable

from ..errors import FlowDPTError, UnknownTaskError
from ..training.config import TrainConfig, parse_yaml


@dataclass
class SuiteBudget:
    """One suite's share of the recipe; train and test tasks come from the catalog's split. Test tasks are
    collected too (few episodes): their score anchors and offline demonstrator prompt come from that history."""

    tasks: str = ""                    # comma-separated globs; "" means "<suite>/*"
    # CND episodes per training task's history; 44, not 20, for a suite no recipe names: on a plugin family
    # (30-step episodes) it left 4 instead of 14 of 48 online training runs stuck on a wrong task (40: 9)
    train_episodes: int = 44
    test_episodes: int = 2             # episodes per held-out task (the last one is the demonstrator's)
    score_episodes: int = 5            # rollouts for each of the random and demonstrator anchors
    eval_seeds: int = 3                # environments (seeds) per evaluated task
    online_episodes: int = 4           # online: episodes from an empty context
    offline_episodes: int = 1          # offline: episodes per seed with the fixed prompt
    eval_train_tasks: int = 0          # training tasks evaluated per domain (evenly spaced by name); 0: all
    eval_test_tasks: int = 0           # held-out tasks evaluated per domain (evenly spaced by name); 0: all
    online_test: bool = True           # evaluate held-out tasks online too
    prompt_size: int = 0               # this suite's offline prompt (e.g. a whole episode); 0: eval.prompt_size
    retrieval_lambda: float | None = None  # this suite's prompted jobs' action mix; None: eval.retrieval_lambda
    # measured costs for --dry-run (this machine, 2 cores): environment steps per second
    collect_steps_per_s: float = 2000.0  # collection, both cores
    eval_steps_per_s: float = 150.0    # evaluation of one task (agent + env, one core), seeds batched

    def __post_init__(self):
        if self.prompt_size < 0:
            raise FlowDPTError(f"recipe suite prompt_size must be >= 0 (0: eval.prompt_size), got {self.prompt_size}")
        if self.retrieval_lambda is not None and self.retrieval_lambda < 0:
            raise FlowDPTError(f"recipe suite retrieval_lambda must be >= 0 (0: the model alone) or unset "
                               f"(eval.retrieval_lambda), got {self.retrieval_lambda}")

    def patterns(self, suite: str) -> str:
        return self.tasks or f"{suite}/*"


@dataclass
class CollectStage:
    workers: int = 2                   # collection processes (one task each at a time)
    seed: int = 0                      # the CND noise and the environments' seeds


@dataclass
class EvalStage:
    workers: int = 2                   # evaluation processes (one batch of jobs each at a time)
    prompt_size: int = 0               # transitions in the offline prompt; 0: the model's context length
    prompt_source: str = "demonstrator"  # demonstrator (its rollouts) | dataset (the end of the task's history)
    prompt_select: str = "auto"        # a prompt longer than the context: last | nearest | auto (as trained)
    seed: int = 0                      # the agents' noise and the environments' seeds
    device: str = "auto"               # auto (CUDA when there is one) | cpu | cuda
    context_gain: bool = True          # held-out tasks also run with another task's prompt and an empty context
    batch_tasks: int = 16              # tasks of one group and condition stepped through one forward per step
    retrieval_lambda: float = 0.0      # > 0: the model's action mixed with the nearest prompt state's (REGENT)

    def __post_init__(self):
        from ..evaluation.prompts import PROMPT_SOURCES
        from ..inference.agent import PROMPT_SELECTS
        for name, value, allowed in (("prompt_source", self.prompt_source, PROMPT_SOURCES),
                                     ("prompt_select", self.prompt_select, PROMPT_SELECTS)):
            if value not in allowed:
                raise FlowDPTError(f"recipe eval.{name} must be one of {', '.join(allowed)}, got {value!r}")
        if self.retrieval_lambda < 0:
            raise FlowDPTError(f"recipe eval.retrieval_lambda must be >= 0 (0: the model alone), "
                               f"got {self.retrieval_lambda}")


@dataclass
class Expect:
    """Measured costs the dry run multiplies with (quote the machine they were measured on)."""
    train_step_s: float = 0.4          # seconds per optimizer step of this recipe's model and batch
    device: str = "this 2-core CPU"    # where train_step_s was measured (printed by --dry-run)
    gpu_count: int = 0                 # > 0: report GPU-hours for training (torchrun on that many GPUs)


@dataclass
class Recipe:
    name: str = "custom"               # printed in reports and --dry-run
    description: str = ""              # one paragraph: what the recipe is for
    suites: dict[str, SuiteBudget] = field(default_factory=dict)  # suite -> its data and evaluation budget
    collect: CollectStage = field(default_factory=CollectStage)   # how the histories are collected
    train: TrainConfig = field(default_factory=TrainConfig)       # the training run (training/config.py)
    eval: EvalStage = field(default_factory=EvalStage)            # how the checkpoint is evaluated
    expect: Expect = field(default_factory=Expect)                # measured costs for --dry-run

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Recipe":
        d = dict(d or {})
        _check_keys(cls, d, "recipe")
        suites = {}
        for name, s in (d.pop("suites", None) or {}).items():
            s = dict(s or {})
            _check_keys(SuiteBudget, s, f"suites.{name}")
            try:
                suites[name] = SuiteBudget(**s)
            except FlowDPTError as e:  # the budget does not know its suite's name; say which one
                raise FlowDPTError(f"suites.{name}: {e}") from None
        out = cls(suites=suites, **{k: v for k, v in d.items() if k in ("name", "description")})
        for key, kind in (("collect", CollectStage), ("eval", EvalStage), ("expect", Expect)):
            if key in d:
                _check_keys(kind, d[key] or {}, key)
                setattr(out, key, kind(**(d[key] or {})))
        if "train" in d:
            out.train = TrainConfig.from_dict(d["train"] or {})
        return out

    def only_suites(self, names: str | Iterable[str]) -> "Recipe":
        """A copy that runs only ``names`` (a list or comma-separated), in that order; a suite it does not name
        gets ``SuiteBudget()`` (a user's family takes a shipped recipe's training and evaluation settings)."""
        if isinstance(names, str):
            names = names.split(",")
        names = list(dict.fromkeys(n.strip() for n in names if n.strip()))
        if not names:
            raise FlowDPTError("--suites needs at least one suite name (comma-separated, e.g. --suites point-goal)")
        out = copy.deepcopy(self)
        out.suites = {n: out.suites.get(n) or SuiteBudget() for n in names}
        # the training block's per-domain levers keep the domains that remain with training tasks (the sampler's)
        from ..tasks import select_tasks
        kept: set[str] = set()
        for n, b in out.suites.items():
            try:
                kept |= {t.domain for t in select_tasks(b.patterns(n)) if t.split == "train"}
            except UnknownTaskError:
                pass  # not registered (yet): the pipeline reports it when it looks for the suite's tasks
        d = out.train.data
        if d.domain_share:
            d.domain_share = {k: v for k, v in d.domain_share.items() if k in kept} or None
        for k in ("nearest_domains", "augment_domains"):
            if getattr(d, k) is not None:
                setattr(d, k, [x for x in getattr(d, k) if x in kept])
        if d.nearest_windows and d.nearest_domains == []:
            d.nearest_windows, d.nearest_domains = 0.0, None  # no suite left that the recipe retrieves for
        if d.augment and d.augment_domains == []:
            d.augment, d.augment_domains = 0.0, None
        return out

    @classmethod
    def load(cls, name_or_path: str | Path) -> "Recipe":
        """A shipped recipe by name (``cpu``, ``paper``) or a YAML path, its ``base`` chain merged in."""
        return cls.from_dict(_read_raw(name_or_path))


def _read_raw(name_or_path: str | Path, chain: tuple[str, ...] = ()) -> dict[str, Any]:
    """A recipe file's mapping merged key by key over its ``base`` (a shipped name, or a path relative to it)."""
    p = Path(name_or_path)
    if p.is_file():
        text, key = p.read_text(), str(p.resolve())
    elif p.suffix == "" and p.name in shipped_recipes():
        text, key = resources.files("flowdpt.configs").joinpath("recipes", f"{p.name}.yaml").read_text(), p.name
    else:
        raise FlowDPTError(f"recipe {str(name_or_path)!r} not found: expected a YAML file or one of the shipped "
                           f"recipes ({', '.join(shipped_recipes())})")
    d = parse_yaml(text, f"recipe {str(name_or_path)!r}") or {}
    if not isinstance(d, dict):
        raise FlowDPTError(f"recipe {str(name_or_path)!r} must be a mapping, got {type(d).__name__}")
    if "base" not in d:
        return d
    base = d.pop("base")
    if key in chain:
        raise FlowDPTError(f"recipe {str(name_or_path)!r}: its base chain loops ({' -> '.join(chain + (key,))})")
    if p.is_file() and not Path(base).is_absolute() and (p.parent / base).is_file():
        base = p.parent / base
    return _merge(_read_raw(base, chain + (key,)), d)


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _check_keys(kind, d: dict[str, Any], where: str) -> None:
    if not isinstance(d, dict):
        raise FlowDPTError(f"recipe section {where!r} must be a mapping, got {type(d).__name__}")
    known = {f.name for f in fields(kind)}
    bad = sorted(set(d) - known)
    if bad:
        raise FlowDPTError(f"unknown field(s) {bad} in recipe section {where!r}; expected some of {sorted(known)}")


def shipped_recipes() -> list[str]:
    folder = resources.files("flowdpt.configs").joinpath("recipes")
    return sorted(f.name[:-5] for f in folder.iterdir() if f.name.endswith(".yaml"))
