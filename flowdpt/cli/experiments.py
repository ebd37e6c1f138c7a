"""Experiment commands, each a resumable collect -> train -> evaluate -> report run: reproduce, ablate, demo."""
from __future__ import annotations

import argparse

from ..errors import FlowDPTError


def add(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser("reproduce", help="collect -> train -> evaluate -> report for a recipe (resumable)")
    r.add_argument("--recipe", default="cpu", help="a shipped recipe (cpu, paper, smoke) or a YAML path")
    r.add_argument("--out", help="output directory (data/, train/, eval/, results.json, report.md)")
    r.add_argument("--stage", action="append", choices=["collect", "train", "evaluate", "report"], help="default: all")
    r.add_argument("--dry-run", action="store_true", help="print the plan and the expected time; run nothing")
    r.add_argument("--workers", type=int, help="evaluation processes (default: the recipe's)")
    r.add_argument("--shard", help="K/N: evaluate only the K-th of N slices of the jobs (a SLURM array)")
    r.add_argument("--no-progress", action="store_true")
    r.add_argument("--suites", help="A[,B]: run only these suites (one the recipe does not name: the default budget)")
    r.set_defaults(fn=cmd_reproduce)

    ab = sub.add_parser("ablate", help="ablations as one command: train the variants alike, evaluate, report")
    ab.add_argument("what", choices=["head", "ad"], help="head: flow vs Gaussian head; ad: DPT vs AD (Vintix I)")
    ab.add_argument("--family", help="the task family (default: detour for head, point-goal for ad)")
    ab.add_argument("--out", required=True, help="the ablation directory (data/, a run dir per arm, eval/, report)")
    ab.add_argument("--steps", type=int, help="training steps of each arm (default: the ablation's budget)")
    ab.add_argument("--seed", type=int, default=0)
    ab.add_argument("--config", help="a TrainConfig YAML or shipped name for both arms (default: a small model)")
    ab.add_argument("--dpt", metavar="CKPT", help="ad: the DPT arm is this checkpoint; AD trains with its config")
    ab.add_argument("--data", metavar="DIR", help="ad: an existing dataset holding the family (no collection)")
    ab.add_argument("--stage", action="append", choices=["collect", "train", "evaluate", "belief", "report"],
                    help="run only this stage (repeatable; default: all; belief: head only)")
    ab.add_argument("--workers", type=int, default=1, help="evaluation processes")
    ab.add_argument("--no-progress", action="store_true")
    ab.set_defaults(fn=cmd_ablate)

    d = sub.add_parser("demo", help="the end-to-end demo: collect, train tiny, evaluate held-out tasks")
    d.add_argument("--out", default="runs/demo")
    d.add_argument("--quick", action="store_true", help="a 2-minute smoke version (thresholds not enforced)")
    d.add_argument("--steps", type=int, help="training steps (default: the demo's budget)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--layout", choices=["paper", "cached"], default="paper", help="cached: keys and values are kept")
    d.set_defaults(fn=cmd_demo)


def cmd_reproduce(a: argparse.Namespace) -> int:
    from ..experiments.recipe import Recipe
    recipe = Recipe.load(a.recipe)
    if a.suites is not None:
        recipe = recipe.only_suites(a.suites)
    if a.dry_run:
        from ..experiments.dry_run import plan, print_plan
        print_plan(plan(recipe))
        return 0
    if not a.out:
        raise FlowDPTError("flowdpt reproduce needs --out DIR (or --dry-run)")
    from ..experiments.reproduce import run
    return run(recipe, a.out, a.stage, workers=a.workers, shard=a.shard, plugins=tuple(a.plugin or ()),
               progress=not a.no_progress)


def cmd_demo(a: argparse.Namespace) -> int:
    from ..experiments.demo import run_demo
    return run_demo(a.out, quick=a.quick, steps=a.steps, seed=a.seed, layout=a.layout)


def cmd_ablate(a: argparse.Namespace) -> int:
    common = dict(steps=a.steps, seed=a.seed, config=a.config, stages=a.stage, workers=a.workers,
                  progress=not a.no_progress)
    from ..experiments import ablate
    if a.what == "ad":
        ablate.run_ad_ablation(a.out, family=a.family or "point-goal", dpt=a.dpt, data=a.data, **common)
    elif a.dpt or a.data:
        raise FlowDPTError("--dpt and --data belong to `flowdpt ablate ad`")
    else:
        ablate.run_head_ablation(a.family or "detour", a.out, **common)
    return 0
