"""Task registry: built-in families, the authors' 255-task table, and user plugins, behind one lookup."""
from __future__ import annotations

import csv
import difflib
import fnmatch
import importlib
import importlib.util
import os
import sys
from importlib import resources
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, Iterable, Mapping

from ..errors import FlowDPTError, UnknownTaskError
from .base import DemonstratorFactory, EnvFactory, Task

# Modules that register families when imported (cheap to import: a suite's package waits for its first env).
BUILTIN_FAMILY_MODULES = ["flowdpt.tasks.point_goal", "flowdpt.tasks.linear_lqr", "flowdpt.tasks.detour"]
# Suite adapters, imported when present (each registers with replace=True over the authors' metadata rows).
DOMAIN_MODULES = [f"flowdpt.tasks.domains.{m}" for m in ("metaworld", "controlgym", "citylearn", "industrial_benchmark",
                                                          "mujoco", "metadrive", "sinergym", "kinetix")]
# pip extra that brings each of the reference's suites (None: no pip route exists).
REFERENCE_EXTRAS = {"mujoco": "mujoco", "metaworld": "metaworld", "industrial_benchmark": "ib",
                    "citylearn": "citylearn", "controlgym": "controlgym", "metadrive": "metadrive",
                    "sinergym": "sinergym", "humenv": "humenv", "kinetix": "kinetix", "bidexhands": None}

_TASKS: dict[str, Task] = {}
_ALIASES: dict[str, str] = {}
_FAMILIES: dict[str, list[str]] = {}
_loaded = False


def register_family(name: str, tasks: Iterable[Task | Mapping[str, Any]], make_env: EnvFactory | None = None,
                    make_demonstrator: DemonstratorFactory | None = None, *, extra: str | None = None,
                    replace: bool = False) -> list[Task]:
    """Register a task family: its tasks, an env factory ``(task, seed) -> gym.Env`` and a demonstrator factory
    ``(task, env) -> Demonstrator``; task names get the ``<name>/`` prefix if they lack it. ``replace=True`` lets a
    family take over existing names (an adapter replacing the authors' metadata-only rows); otherwise a clash is
    an error, so plugins never shadow each other silently."""
    _ensure_loaded()
    return _register(name, tasks, make_env, make_demonstrator, extra=extra, replace=replace)


def reference_task(name: str) -> Task | None:
    """The task registered under the full name ``name`` right now, or ``None`` (no aliases, never raises): until an
    adapter replaces it, the authors'-table row, whose values (``reward_scale``, ``episode_sparsity``,
    ``.reference``) an adapter building its own rows carries over."""
    _ensure_loaded()
    return _TASKS.get(name)


def unregister(names: Iterable[str]) -> list[Task]:
    """Remove the tasks with these full names (and their family entries and aliases) and return them, in the order
    given: for an adapter whose tasks take over rows under a *new* name, which ``register_family(replace=True)``
    does not replace. An unknown name is an error, and then nothing is removed; a family left empty stays."""
    _ensure_loaded()
    names = list(dict.fromkeys(names))
    missing = [n for n in names if n not in _TASKS]
    if missing:
        raise UnknownTaskError(f"cannot unregister {', '.join(repr(n) for n in missing)}: no task is registered "
                               f"under that full name (aliases are not accepted)")
    removed = [_TASKS.pop(n) for n in names]
    gone = set(names)
    for alias in [a for a, target in _ALIASES.items() if target in gone]:
        del _ALIASES[alias]
    for family, members in _FAMILIES.items():  # a family left empty keeps its key (and place) for a re-register
        _FAMILIES[family] = [n for n in members if n not in gone]
    return removed


def _register(name, tasks, make_env, make_demonstrator, *, extra=None, replace=False) -> list[Task]:
    if "/" in name or not name:
        raise FlowDPTError(f"family name {name!r} must be non-empty and contain no '/'")
    made = []
    for t in tasks:
        if isinstance(t, Mapping):
            t = Task(**{"domain": name, **t})
        if not t.name.startswith(name + "/"):
            t = t.replace(name=f"{name}/{t.name}")
        if t.split not in ("train", "test"):
            raise FlowDPTError(f"task {t.name!r}: split must be 'train' or 'test', got {t.split!r}")
        t = t.replace(make_env_fn=make_env or t.make_env_fn,
                      make_demonstrator_fn=make_demonstrator or t.make_demonstrator_fn,
                      extra=extra if extra is not None else t.extra)
        if t.name in _TASKS and not replace:
            raise FlowDPTError(f"task {t.name!r} is registered already (pass replace=True to override)")
        old = _TASKS.get(t.name)
        if old is not None and old.reference and not t.reference:
            t = t.replace(reference=old.reference)
        _TASKS[t.name] = t
        for a in t.aliases + ((old.aliases if old else ())):
            _ALIASES[a] = t.name
        made.append(t)
    _FAMILIES[name] = sorted(set(_FAMILIES.get(name, [])) | {t.name for t in made})
    return made


def _load_reference_table() -> None:
    with resources.files("flowdpt.tasks").joinpath("reference_tasks.csv").open() as f:
        rows = list(csv.DictReader(f))
    by_domain: dict[str, list[Task]] = {}
    for r in rows:
        num = lambda k: float(r[k]) if r[k] not in ("", None) else None  # noqa: E731
        dim = lambda k: int(r[k]) if r[k] else None  # noqa: E731
        ref = {"random_score": num("random_score"), "expert_score": num("expert_score"),
               "reward_scale": num("reward_scale"), "episode_sparsity": num("episode_sparsity"),
               "group": r["group"], "split": r["split"]}
        by_domain.setdefault(r["domain"], []).append(Task(
            name=f"{r['domain']}/{r['task_name']}", domain=r["domain"], group=r["group"], split=r["split"],
            obs_dim=dim("obs_dim"), action_dim=dim("action_dim"), episode_length=None,
            reward_scale=ref["reward_scale"], episode_sparsity=ref["episode_sparsity"],
            random_score=ref["random_score"], demonstrator_score=ref["expert_score"],
            extra=REFERENCE_EXTRAS.get(r["domain"]), aliases=(r["task_name"],), reference=ref))
    for domain, tasks in by_domain.items():
        _register(domain, tasks, None, None, extra=REFERENCE_EXTRAS.get(domain))


def load_plugins(modules: Iterable[str] = ()) -> None:
    """Import plugin modules (``--plugin``, ``$FLOWDPT_PLUGINS``, entry points in group ``flowdpt.tasks``)."""
    _ensure_loaded()
    _import_plugins([m for m in modules if m] + _env_plugins())  # imported already: a no-op
    for ep in entry_points(group="flowdpt.tasks"):
        obj = ep.load()
        if callable(obj):
            obj()


def _env_plugins() -> list[str]:
    return [m.strip() for m in os.environ.get("FLOWDPT_PLUGINS", "").split(",") if m.strip()]


def _import_plugins(names: Iterable[str]) -> None:
    """Import each plugin: a module name (on ``sys.path``) or the path of a ``.py`` file, imported under its
    stem (once, however often it is named), so a plugin runs from where it lies without a PYTHONPATH."""
    for name in names:
        try:
            if name.endswith(".py"):
                _import_file(Path(name))
            else:
                importlib.import_module(name)
        except ImportError as e:
            raise FlowDPTError(f"could not import plugin module {name!r}: {e}") from e


def _import_file(path: Path) -> None:
    if not path.is_file():
        raise ImportError(f"no such file {str(path)!r}")
    mod = sys.modules.get(path.stem)
    if mod is not None and Path(getattr(mod, "__file__", "") or "").resolve() == path.resolve():
        return
    if mod is not None:
        raise ImportError(f"a module named {path.stem!r} is imported already, from {mod.__file__}")
    spec = importlib.util.spec_from_file_location(path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[path.stem] = mod
    try:
        spec.loader.exec_module(mod)
    except BaseException:
        del sys.modules[path.stem]
        raise


def _ensure_loaded() -> None:
    """Fill the registry on first use: the authors' table, the built-in families, the suite adapters present,
    and the modules of ``$FLOWDPT_PLUGINS``, so the Python API (``get_task``) sees the families the CLI sees."""
    global _loaded
    if _loaded:
        return
    _loaded = True
    _load_reference_table()
    for mod in BUILTIN_FAMILY_MODULES:
        importlib.import_module(mod)
    for mod in DOMAIN_MODULES:
        if importlib.util.find_spec(mod) is not None:
            importlib.import_module(mod)
    _import_plugins(_env_plugins())


def get_task(name: str) -> Task:
    """Look a task up by full name (``point-goal/angle-009.0``) or by the authors' bare name (``Hopper-v4``)."""
    _ensure_loaded()
    if name in _TASKS:
        return _TASKS[name]
    if name in _ALIASES:
        return _TASKS[_ALIASES[name]]
    known = list(_TASKS) + list(_ALIASES)
    # completions of a cut-off name first: difflib alone ties 'angle-00' with 'angle-306.0' and drops 'angle-000.0'
    close = sorted(k for k in known if k.startswith(name))[:3]
    close += [c for c in difflib.get_close_matches(name, known, n=3, cutoff=0.5) if c not in close][:3 - len(close)]
    hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else \
        "; `flowdpt tasks list` shows every task"
    raise UnknownTaskError(f"unknown task {name!r}{hint}")


def all_tasks() -> list[Task]:
    _ensure_loaded()
    return [_TASKS[k] for k in sorted(_TASKS)]


def families() -> dict[str, list[str]]:
    _ensure_loaded()
    return dict(_FAMILIES)


def select_tasks(patterns: str | Iterable[str], *, domain: str | None = None, split: str | None = None) -> list[Task]:
    """Tasks matching any of ``patterns`` (comma-separated shell globs, full or bare names, or the words
    ``train``/``test``/``all``). A pattern that matches nothing is an error naming it."""
    _ensure_loaded()
    if isinstance(patterns, str):
        patterns = [p.strip() for p in patterns.split(",") if p.strip()]
    chosen: dict[str, Task] = {}
    for pat in patterns:
        if pat in ("all", "train", "test", "*"):
            hits = [t for t in _TASKS.values() if pat in ("all", "*") or t.split == pat]
        else:
            hits = [t for t in _TASKS.values()
                    if fnmatch.fnmatchcase(t.name, pat) or any(fnmatch.fnmatchcase(a, pat) for a in t.aliases)]
        if not hits:
            get_task(pat)  # raises with close-name suggestions
        chosen.update({t.name: t for t in hits})
    out = [t for t in chosen.values() if (domain is None or t.domain == domain) and (split is None or t.split == split)]
    return sorted(out, key=lambda t: t.name)
