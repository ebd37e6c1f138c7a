"""What a rerun of ``flowdpt reproduce`` into a used folder must redo, from each stage's recorded inputs.

Each stage's outputs were made from some of the recipe's fields: collection from the suites' data budgets
and the collect seed; training from those and the train section; evaluation from those, the eval section
and the suites' evaluation fields. The folder records them per stage (``stages.json``); comparing them with
the recipe at hand names the stages whose outputs are stale and the fields that made them so. Fields that
change no number (worker counts, logging, measured costs, the recipe's name) are left out.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Sequence

from ..errors import FlowDPTError
from .recipe import Recipe

RECORD = "stages.json"            # per stage: the inputs its outputs were made with
TRACKED = ("collect", "train", "evaluate")  # the report is rebuilt from results.json on every run
DATA_FIELDS = ("tasks", "train_episodes", "test_episodes", "score_episodes")
EVAL_FIELDS = ("eval_seeds", "online_episodes", "offline_episodes", "eval_train_tasks", "eval_test_tasks",
               "online_test", "prompt_size", "retrieval_lambda")
# training fields that change no weight (or are set from --out and the suites)
TRAIN_IGNORED = {"out_dir", "data.root", "data.tasks", "threads", "tensorboard", "keep_checkpoints", "log_every",
                 "save_every"}


def _flat(prefix: str, d: Any, out: dict[str, Any], ignored: set[str] = frozenset(), rel: str = "") -> None:
    if isinstance(d, dict) and d:
        for k, v in d.items():
            _flat(f"{prefix}.{k}", v, out, ignored, f"{rel}.{k}" if rel else str(k))
    elif rel not in ignored:
        out[prefix] = d


def stage_inputs(recipe: Recipe, suites: Sequence[str]) -> dict[str, dict[str, Any]]:
    """{stage: {recipe field: value}} for ``suites`` (the recipe's suites that run here). A stage's inputs
    include those of the stages before it: new data means a new training, a new checkpoint a new evaluation."""
    collect: dict[str, Any] = {"collect.seed": recipe.collect.seed}
    evaluate: dict[str, Any] = {}
    for s in suites:
        b = recipe.suites[s]
        collect.update({f"suites.{s}.{k}": getattr(b, k) for k in DATA_FIELDS})
        evaluate.update({f"suites.{s}.{k}": getattr(b, k) for k in EVAL_FIELDS})
    train = dict(collect)
    _flat("train", recipe.train.to_dict(), train, TRAIN_IGNORED)
    _flat("eval", {k: v for k, v in dataclasses.asdict(recipe.eval).items() if k != "workers"}, evaluate)
    out = {"collect": collect, "train": train, "evaluate": {**train, **evaluate}}
    return json.loads(json.dumps(out))  # tuples as lists, as they come back from the record


def read_record(out: Path, suites_of: Any) -> dict[str, dict[str, Any]] | None:
    """The recorded inputs of each stage, or None for a folder no reproduction wrote. A folder from before
    the record holds recipe.json only: every stage was made from it. ``suites_of(recipe)``: its suites
    that run here."""
    for name in (RECORD, "recipe.json"):
        path = out / name
        if not path.exists():
            continue
        try:
            d = json.loads(path.read_text())
            if name == RECORD:
                if not (isinstance(d, dict) and all(isinstance(d.get(s), dict) for s in TRACKED)):
                    raise ValueError(f"expected an object with {', '.join(TRACKED)}")
                return d
            old = Recipe.from_dict(d)
            return stage_inputs(old, suites_of(old))
        except (ValueError, TypeError, FlowDPTError) as e:
            raise FlowDPTError(f"{path}: cannot be read as the record of this folder's recipe ({e}); "
                               f"expected the file flowdpt reproduce wrote, or use another --out") from None
    return None


def differences(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """``field: old -> new`` for every field that differs (``(none)`` where one side lacks it)."""
    keys = sorted(set(old) | set(new))
    return [f"{k}: {old.get(k, '(none)')} -> {new.get(k, '(none)')}" for k in keys
            if k not in old or k not in new or old[k] != new[k]]


def data_changes(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Changes to data already collected: a budget of a suite in both recipes, or the seed. A suite added
    or dropped changes no history on disk."""
    def shared(k: str) -> bool:
        return not k.startswith("suites.") or (k in old and k in new)
    return differences({k: v for k, v in old.items() if shared(k)}, {k: v for k, v in new.items() if shared(k)})


def plan_reruns(out: Path, recorded: dict[str, dict] | None, current: dict[str, dict],
                stages: Sequence[str], order: Sequence[str]) -> dict[str, list[str]]:
    """{stale stage: its changed fields} for the stages about to run; refuses (one line) a change to
    collected data, and a requested stage whose inputs come from a stale stage that is not requested."""
    if recorded is None:
        return {}
    stale = {s: differences(recorded[s], current[s]) for s in TRACKED if recorded[s] != current[s]}
    bad = data_changes(recorded["collect"], current["collect"])
    if bad:
        raise FlowDPTError(f"{out}: the recipe's data settings differ from those {out / 'data'} was collected with "
                           f"({'; '.join(bad)}); collecting again would discard histories, so use another --out "
                           f"(or restore the recipe, or remove {out / 'data'})")
    for s in stages:
        before = [u for u in order[:order.index(s)] if u in stale and u not in stages]
        if before:
            u = before[0]
            raise FlowDPTError(f"{out}: the recipe's {u} inputs changed since that stage ran "
                               f"({'; '.join(stale[u][:4])}); run the {u} stage before {s} (or every stage)")
    return {s: d for s, d in stale.items() if s in stages}


def write_record(out: Path, recorded: dict[str, dict] | None, current: dict[str, dict],
                 stages: Sequence[str]) -> None:
    """Record the inputs of the stages about to run (once their stale outputs are gone); the others keep theirs."""
    from ..data.format import write_json_atomic
    rec = {s: current[s] if recorded is None or s in stages else recorded[s] for s in TRACKED}
    write_json_atomic(out / RECORD, rec)
