"""The package's layers: data flows one way, so a lower layer never imports a higher one.

Imports are read statically (``ast``), function-local ones included, so a lazy import that would close a
cycle (``experiments`` importing ``cli`` while ``cli`` imports ``experiments``) fails here as a top-level one would.
"""
from __future__ import annotations

import ast
from pathlib import Path

import flowdpt

ROOT = Path(flowdpt.__file__).parent

# Lowest first. A unit (a top-level module or subpackage of flowdpt) may import units of lower layers only, and
# the units of one layer may not import each other: a new module must be given its place here.
LAYERS: list[set[str]] = [
    {"errors", "console", "configs"},  # configs: YAML files, no code
    {"atomic"},                # durable atomic writes that refuse symbolic links
    {"locks", "shards"},
    {"tasks"},                 # the catalog, environment adapters and the demonstrators that need no training
    {"demonstrators"},         # the ones that do (SB3, PPO in JAX): training needs the tasks' environments
    {"data"},                  # the HDF5 format and the DPT sampler
    {"collection"},            # CND, writing that format
    {"model"},
    {"training"},
    {"inference"},             # the agent loads a training checkpoint
    {"evaluation", "interop"},
    {"experiments"},           # experiments: the demo, the ablations and reproduce, on one stage runner
    {"cli"},
]
RANK = {unit: i for i, layer in enumerate(LAYERS) for unit in layer}


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imported(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """(line, absolute module name) of every flowdpt import in ``source``, the text of ``module``;
    ``from X import name`` counts as ``X.name``, which names a submodule where it is one."""
    package = module if is_package else module.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                target = ".".join(parts[: len(parts) - node.level + 1] + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out += [(node.lineno, f"{target}.{a.name}") for a in node.names]
    return sorted((line, name) for line, name in out if name == "flowdpt" or name.startswith("flowdpt."))


# what the root package exports besides its units: the version (no import), and the Agent (lazily, from inference)
ROOT_NAMES = {"__version__": None, "Agent": "inference"}


def _unit(module: str) -> str | None:
    """The unit ``module`` belongs to; None for the root package itself."""
    parts = module.split(".")
    return ROOT_NAMES.get(parts[1], parts[1]) if len(parts) > 1 else None


def test_every_unit_of_the_package_has_a_layer():
    units = {p.stem for p in ROOT.glob("*.py") if p.stem != "__init__"}
    units |= {p.parent.name for p in ROOT.glob("*/__init__.py")}
    assert units - RANK.keys() == set(), "give these modules a layer in LAYERS"
    assert RANK.keys() - units == set(), "LAYERS names modules that no longer exist"


def test_no_layer_imports_a_higher_or_a_sibling_one():
    wrong = []
    for path in sorted(ROOT.rglob("*.py")):
        module = _module_name(path)
        src = _unit(module)
        for line, name in _imported(path.read_text(), module, path.name == "__init__.py"):
            dst = _unit(name)
            if src is None or dst is None or dst == src:
                continue  # the root package's own imports and version, and a unit's own modules
            if RANK[dst] >= RANK[src]:
                wrong.append(f"{path.relative_to(ROOT.parent)}:{line} imports {name} ({src} -> {dst})")
    assert wrong == []


def test_the_import_reader_resolves_relative_and_lazy_imports():
    """The check can fail: a function-local relative import of a higher layer is read and resolved."""
    lazy = ("import numpy\nfrom . import base\n\ndef f():\n    from ..cli import main\n"
            "    import flowdpt.experiments.demo\n")
    assert _imported(lazy, "flowdpt.tasks.point_goal") == [
        (2, "flowdpt.tasks.base"), (5, "flowdpt.cli.main"), (6, "flowdpt.experiments.demo")]
    assert _imported("from .registry import get_task\n", "flowdpt.tasks", is_package=True) == [
        (1, "flowdpt.tasks.registry.get_task")]
