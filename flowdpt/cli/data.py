"""Data commands: ``tasks list``, ``collect``, ``data check`` and ``data merge``."""
from __future__ import annotations

import argparse
import json
import sys
import warnings

from ..console import print_table


def add(sub: argparse._SubParsersAction) -> None:
    tasks = sub.add_parser("tasks", help="the task catalog").add_subparsers(dest="sub", required=True)
    tl = tasks.add_parser("list", help="list tasks")
    tl.add_argument("--domain")
    tl.add_argument("--split", choices=["train", "test"])
    tl.add_argument("--json", action="store_true")
    tl.set_defaults(fn=cmd_tasks_list)

    c = sub.add_parser("collect", help="Continuous Noise Distillation data collection (resumable)")
    c.add_argument("--tasks", required=True, help="comma-separated globs, e.g. 'point-goal/*'")
    c.add_argument("--out", required=True)
    c.add_argument("--episodes", type=int, default=200, help="episodes per history")
    c.add_argument("--histories", type=int, default=1, help="history files per task")
    c.add_argument("--schedule", default="power", help="noise schedule: power, linear, exponential")
    c.add_argument("--power", type=float, default=1.0, help="p of the power schedule (1 - n/N)^p")
    c.add_argument("--score-episodes", type=int, default=20)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--workers", type=int, default=0, help="parallel processes (0: one per core)")
    c.add_argument("--shard", help="K/N: collect only the K-th of N disjoint slices of the task list")
    c.add_argument("--overwrite", action="store_true", help="collect again tasks collected with other settings")
    c.set_defaults(fn=cmd_collect)

    data = sub.add_parser("data", help="dataset tools").add_subparsers(dest="sub", required=True)
    dc = data.add_parser("check", help="validate a dataset directory")
    dc.add_argument("dir")
    dc.add_argument("--json", action="store_true")
    dc.add_argument("--fast", action="store_true", help="check layouts only, not every value")
    dc.set_defaults(fn=cmd_data_check)
    dmg = data.add_parser("merge", help="merge the datasets of collection shards into one directory")
    dmg.add_argument("out")
    dmg.add_argument("sources", nargs="+")
    dmg.add_argument("--move", action="store_true", help="move the task directories instead of copying them")
    dmg.set_defaults(fn=cmd_data_merge)


def cmd_tasks_list(a: argparse.Namespace) -> int:
    from ..tasks import all_tasks
    rows = []
    for t in all_tasks():
        if (a.domain and t.domain != a.domain) or (a.split and t.split != a.split):
            continue
        ref = t.reference or {}
        rows.append({"task": t.name, "domain": t.domain, "group": t.group, "split": t.split, "obs": t.obs_dim,
                     "act": t.action_dim, "ep_len": t.episode_length, "rs": t.reward_scale,
                     "random": t.random_score, "demonstrator": t.demonstrator_score,
                     "ref_random": ref.get("random_score"), "ref_expert": ref.get("expert_score"),
                     "runnable": "yes" if t.runnable else f"needs [{t.extra}]" if t.extra else "no"})
    if a.json:
        print(json.dumps(rows, indent=1))
    else:
        print_table(rows, ["task", "group", "split", "obs", "act", "ep_len", "rs", "random", "demonstrator",
                           "ref_random", "ref_expert", "runnable"])
        print(f"{len(rows)} tasks")
    return 0


def cmd_collect(a: argparse.Namespace) -> int:
    from ..collection import CollectConfig, collect
    cfg = CollectConfig(episodes=a.episodes, histories=a.histories, schedule=a.schedule,
                        schedule_kwargs={"p": a.power} if a.schedule == "power" else {},
                        score_episodes=a.score_episodes, seed=a.seed, workers=a.workers)
    with warnings.catch_warnings(record=True) as caught:  # shown as one plain line each, not with source lines
        warnings.simplefilter("always", UserWarning)
        rows = collect(a.tasks, a.out, cfg, plugins=tuple(a.plugin or ()), shard=a.shard, overwrite=a.overwrite)
    for w in caught:
        if issubclass(w.category, UserWarning) and str(w.message).startswith("collect:"):
            print(f"warning: {w.message}", file=sys.stderr)
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    done = [r for r in rows if not r["skipped"]]
    if done:
        print_table(done, ["task", "transitions", "episodes", "random_score", "first_tenth", "last_tenth",
                           "demonstrator_score", "steps_per_second"])
    print(f"collected {len(done)} task(s), skipped {len(rows) - len(done)} complete task(s) -> {a.out}")
    return 0


def cmd_data_check(a: argparse.Namespace) -> int:
    from ..data.check import check_dataset
    rep = check_dataset(a.dir, deep=not a.fast)
    if a.json:
        print(json.dumps(rep, indent=1))
    else:
        for e in rep["errors"]:
            print(f"error: {e}", file=sys.stderr)
        if rep.get("per_task"):
            print_table(rep["per_task"], ["task", "group", "split", "obs_dim", "action_dim", "files", "episodes",
                                          "transitions"])
        print(f"{'OK' if rep['ok'] else 'FAILED'}: {rep['tasks']} tasks, {rep.get('groups', 0)} groups, "
              f"{rep.get('files', 0)} files, {rep.get('episodes', 0)} episodes, "
              f"{rep.get('transitions', 0)} transitions, {len(rep['errors'])} error(s)")
    return 0 if rep["ok"] else 1


def cmd_data_merge(a: argparse.Namespace) -> int:
    from ..data.check import merge_datasets
    print(f"merged {merge_datasets(a.out, a.sources, move=a.move)} task(s) into {a.out}")
    return 0
