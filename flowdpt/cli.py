"""The ``flowdpt`` command line: tasks, collect, data, model, train, eval, demo, bench."""
from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Sequence

from .errors import FlowDPTError


def _fmt(x: Any, nd: int = 2) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{nd}f}" if abs(x) < 1e5 else f"{x:.3g}"
    return str(x)


def print_table(rows: list[dict[str, Any]], cols: Sequence[str], file=None) -> None:
    file = file or sys.stdout
    cells = [[_fmt(r.get(c)) for c in cols] for r in rows]
    w = [max(len(c), *(len(row[i]) for row in cells)) if cells else len(c) for i, c in enumerate(cols)]
    print("  ".join(c.ljust(w[i]) for i, c in enumerate(cols)), file=file)
    print("  ".join("-" * w[i] for i in range(len(cols))), file=file)
    for row in cells:
        print("  ".join(v.ljust(w[i]) for i, v in enumerate(row)), file=file)


# ------------------------------------------------------------------------------------------------ tasks
def cmd_tasks_list(a) -> int:
    from .tasks import all_tasks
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


# ---------------------------------------------------------------------------------------------- collect
def cmd_collect(a) -> int:
    from .collection import CollectConfig, collect
    cfg = CollectConfig(episodes=a.episodes, histories=a.histories, schedule=a.schedule,
                        schedule_kwargs={"p": a.power} if a.schedule == "power" else {},
                        score_episodes=a.score_episodes, seed=a.seed, workers=a.workers)
    rows = collect(a.tasks, a.out, cfg, plugins=tuple(a.plugin or ()))
    done = [r for r in rows if not r["skipped"]]
    skipped = len(rows) - len(done)
    if done:
        print_table(done, ["task", "transitions", "episodes", "random_score", "first_tenth", "last_tenth",
                           "demonstrator_score", "steps_per_second"])
    print(f"collected {len(done)} task(s), skipped {skipped} complete task(s) -> {a.out}")
    return 0


# ------------------------------------------------------------------------------------------------- data
def cmd_data_check(a) -> int:
    from .data.check import check_dataset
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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="flowdpt", description=__doc__)
    p.add_argument("--plugin", action="append", help="import this module first (it may register task families)")
    sub = p.add_subparsers(dest="cmd", required=True)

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
    c.set_defaults(fn=cmd_collect)

    data = sub.add_parser("data", help="dataset tools").add_subparsers(dest="sub", required=True)
    dc = data.add_parser("check", help="validate a dataset directory")
    dc.add_argument("dir")
    dc.add_argument("--json", action="store_true")
    dc.add_argument("--fast", action="store_true", help="check layouts only, not every value")
    dc.set_defaults(fn=cmd_data_check)

    _add_model_commands(sub)
    return p


def _add_model_commands(sub) -> None:
    """Model-side commands; their modules (and torch) are imported only when one runs."""


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.plugin:
            from .tasks import load_plugins
            load_plugins(args.plugin)
        return int(args.fn(args) or 0)
    except FlowDPTError as e:
        print(f"flowdpt: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("flowdpt: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
