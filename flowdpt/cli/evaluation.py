"""Evaluation commands: ``eval``, ``eval-merge`` (sharded evaluations into one), ``analyze``, ``analyze-report``."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..console import print_table
from ..errors import FlowDPTError

MODES = ["online", "offline"]


def add(sub: argparse._SubParsersAction) -> None:
    e = sub.add_parser("eval", help="evaluate a checkpoint online or offline on real environments")
    e.add_argument("checkpoint", help="a checkpoint or run directory")
    e.add_argument("--tasks", default="test", help="globs, or train / test / all")
    e.add_argument("--mode", choices=MODES, default="online")
    e.add_argument("--episodes", type=int, default=10)
    e.add_argument("--seeds", type=int, default=5)
    e.add_argument("--prompt-size", type=int, action="append", help="offline prompt size (repeatable)")
    e.add_argument("--prompt-source", choices=["dataset", "demonstrator"], default="demonstrator",
                   help="demonstrator: its rollouts; dataset: the end of the task's history in --data")
    e.add_argument("--data", help="dataset directory for --prompt-source dataset")
    e.add_argument("--out", default=None, help="output directory (default: <run>/eval/<checkpoint>-<mode>, "
                                               "or eval-<checkpoint>-<mode> beside a checkpoint outside a run)")
    e.add_argument("--device", default="auto")
    e.add_argument("--steps", type=int, help="Heun steps (default: the checkpoint's, 32)")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--other-prompt", action="store_true", help="offline: also with another task's prompt (same group)")
    e.add_argument("--empty-context", action="store_true", help="offline: also with an empty context (the query alone)")
    e.add_argument("--policy", choices=["model", "retrieval"], default="model",
                   help="retrieval: the nearest prompt state's action, no model (REGENT's baseline; offline only)")
    e.add_argument("--retrieval-lambda", type=float, default=0.0,
                   help="> 0: mix in the nearest prompt state's action, weight exp(-lambda d/d_max) (REGENT)")
    e.add_argument("--prompt-select", choices=["auto", "last", "nearest"], default="auto", help="of a prompt longer "
                   "than the context: its last transitions, or those nearest the observation (auto: as trained)")
    e.add_argument("--workers", type=int, default=1, help="batches of tasks evaluated in parallel processes")
    e.add_argument("--batch-tasks", type=int, default=16, help="tasks of one group stepped through one forward")
    e.add_argument("--shard", help="K/N: run only the K-th of N disjoint slices of the jobs (then `eval-merge`)")
    e.set_defaults(fn=cmd_eval)

    em = sub.add_parser("eval-merge", help="merge the results of sharded `eval --shard` runs into one")
    em.add_argument("dirs", nargs="+", metavar="DIR", help="the evaluation directories of the shards")
    em.add_argument("--out", required=True, help="the merged evaluation directory")
    em.add_argument("--mode", choices=MODES, default="online", help="which of the shards' results to merge")
    em.set_defaults(fn=cmd_eval_merge)

    an = sub.add_parser("analyze", help="the paper's analyses of a checkpoint: prompt sweep, online curves, belief")
    an.add_argument("checkpoint", help="a checkpoint or run directory")
    an.add_argument("--out", required=True, help="the report directory")
    an.add_argument("--analysis", action="append", choices=["prompt-sweep", "online", "belief"], help="default: all")
    an.add_argument("--tasks", default="test", help="held-out tasks analysed (globs, or train / test / all)")
    an.add_argument("--train-tasks", default="train", help="training tasks of the online curves")
    an.add_argument("--belief-tasks", help="tasks of the belief analysis (default: the first two of --tasks)")
    an.add_argument("--episodes", type=int, help="episodes per seed (default: 10 online, 2 offline)")
    an.add_argument("--seeds", type=int, default=3)
    an.add_argument("--prompt-source", choices=["dataset", "demonstrator"], default="demonstrator",
                    help="demonstrator: its rollouts; dataset: the end of the task's history in --data")
    an.add_argument("--data", help="dataset directory for --prompt-source dataset")
    an.add_argument("--workers", type=int, default=1)
    an.add_argument("--seed", type=int, default=0)
    an.set_defaults(fn=cmd_analyze)

    ar = sub.add_parser("analyze-report", help="rebuild DIR/report.md and its PNGs from `analyze`'s JSON alone")
    ar.add_argument("dir", help="the report directory of an earlier `analyze --out`")
    ar.set_defaults(fn=cmd_analyze_report)


def cmd_eval(a: argparse.Namespace) -> int:
    from ..evaluation.conditions import condition_jobs
    from ..evaluation.evaluate import select_checkpoint_tasks, write_results
    from ..evaluation.jobs import load_records, run_jobs
    from ..training.checkpoint import read_checkpoint_info
    config, metadata, ck = read_checkpoint_info(a.checkpoint)
    tasks = select_checkpoint_tasks(metadata, a.tasks)
    if isinstance(config.get("converted_from"), dict):  # the authors' weights on flowdpt's envs
        from ..interop import layout_warning
        for w in filter(None, (layout_warning(t, metadata[t]) for t in tasks)):
            print(f"warning: {w}", file=sys.stderr)
    if a.mode == "offline" and a.prompt_source == "dataset" and not a.data:
        raise FlowDPTError("--prompt-source dataset needs --data DIR (the dataset holding the tasks' histories)")
    if a.mode == "offline":
        sizes = a.prompt_size or [int(config["model"]["context_len"])]
        pool = [n for n in metadata]  # another task's prompt: one of the checkpoint's tasks of the group
        conds = ("own",) + (("other",) if a.other_prompt else ())
        jobs = [j for k in sizes for j in condition_jobs(tasks, conds, prompt_size=int(k), episodes=a.episodes,
                                                         seeds=a.seeds, prompt_source=a.prompt_source, pool=pool)]
        if a.empty_context:  # the context-free baseline: the query alone
            jobs += condition_jobs(tasks, ("empty",), prompt_size=0, episodes=a.episodes, seeds=a.seeds)
    else:
        jobs = condition_jobs(tasks, ("online",), prompt_size=0, episodes=a.episodes, seeds=a.seeds)
    # the retrieval baseline's results never share a directory with the model's (the job keys are the same)
    suffix = "-retrieval" if a.policy == "retrieval" else f"-mix{a.retrieval_lambda:g}" if a.retrieval_lambda else ""
    suffix += f"-{a.prompt_select}" if a.prompt_select != "auto" and a.policy == "model" else ""
    out = Path(a.out) if a.out else default_eval_dir(ck, f"{a.mode}{suffix}")
    done = run_jobs(ck, jobs, out, workers=a.workers, data=a.data, device=a.device, seed0=a.seed,
                    plugins=tuple(a.plugin or ()), steps=a.steps, batch_tasks=a.batch_tasks, shard=a.shard,
                    policy=a.policy, retrieval_lambda=a.retrieval_lambda, prompt_select=a.prompt_select)
    print(f"{done['done']} job(s) run, {done['skipped']} already done -> {out / 'jobs'}")
    if a.shard:
        print(f"shard {a.shard} done; once every shard has run: flowdpt eval-merge --mode {a.mode} --out OUT "
              f"DIR [DIR ...]")
        return 0
    records = load_records(out, jobs)
    controls = ("other", "empty")
    own = [r for r in records if r.get("condition") not in controls]
    res = write_results(out, own, a.mode, {k: v for k, v in vars(a).items() if k != "fn"})
    _print_eval(res, a.mode, out)
    if any(r.get("condition") in controls for r in records):
        from ..data.format import write_json_atomic
        from ..evaluation.report import context_gain_table
        res["context_gain"] = context_gain_table(own, records)
        res.update({f"records_{c}": [r for r in records if r.get("condition") == c] for c in controls})
        write_json_atomic(out / "results.json", res)
        print("context gain (mean normalised score with the task's own prompt minus with another task's prompt, "
              "and minus with an empty context):")
        cols = ["task", "own"] + [k for k in ("other", "empty", "gain_other", "gain_empty")
                                  if any(k in g for g in res["context_gain"].values())]
        print_table([{"task": t, **g} for t, g in res["context_gain"].items()], cols)
    return 0


def cmd_eval_merge(a: argparse.Namespace) -> int:
    from ..evaluation.evaluate import write_results
    from ..evaluation.jobs import load_records
    records = [r for r in load_records(a.dirs) if r.get("mode") == a.mode]
    if not records:
        raise FlowDPTError(f"no {a.mode} job results under {', '.join(a.dirs)} (expected <dir>/jobs/*.json)")
    out = Path(a.out)
    _print_eval(write_results(out, records, a.mode, {"merged_from": a.dirs}), a.mode, out)
    return 0


def _print_eval(res: dict, mode: str, out) -> None:
    x = "episode" if mode == "online" else "prompt_size"
    rows = [{x: c[x], "iqm": c["iqm"], "ci_low": c["low"], "ci_high": c["high"]}
            for c in res["summary"]["overall"]["curve"]]
    print_table(rows, [x, "iqm", "ci_low", "ci_high"])
    per = [{"task": t, "mean_normalized": s["mean"]} for t, s in res["summary"]["overall"]["per_task"].items()]
    print_table(per, ["task", "mean_normalized"])
    print(f"results: {out / 'results.json'}  plot: {out / (mode + '.png')}")


def cmd_analyze(a: argparse.Namespace) -> int:
    import time
    from ..evaluation import analyses
    from ..evaluation.evaluate import select_checkpoint_tasks
    from ..training.checkpoint import read_checkpoint_info
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    config, metadata, ck = read_checkpoint_info(a.checkpoint)
    L = int(config["model"]["context_len"])
    test = select_checkpoint_tasks(metadata, a.tasks)
    common = dict(context_len=L, seeds=a.seeds, source=a.prompt_source, data=a.data, workers=a.workers,
                  seed0=a.seed, plugins=tuple(a.plugin or ()))
    for name in a.analysis or analyses.ANALYSES:
        t0 = time.perf_counter()
        if name == "prompt-sweep":
            res = analyses.prompt_sweep(ck, test, out / "prompt-sweep", episodes=a.episodes or 2, **common)
        elif name == "online":
            train = select_checkpoint_tasks(metadata, a.train_tasks)
            res = analyses.online_curves(ck, train, test, out / "online", episodes=a.episodes or 10, **common)
        else:
            from ..inference import Agent
            tasks = select_checkpoint_tasks(metadata, a.belief_tasks) if a.belief_tasks else test[:2]
            res = analyses.belief(Agent.load(ck, device="cpu", seed=a.seed), tasks, source=a.prompt_source,
                                  data=a.data, seed=a.seed)
        res["wall_s"] = time.perf_counter() - t0
        print(f"{name}: {res['wall_s']:.0f} s -> {analyses.save(out, res)}")
    print(f"report: {analyses.write_report(out)}")
    return 0


def cmd_analyze_report(a: argparse.Namespace) -> int:
    from ..evaluation import analyses
    print(f"report: {analyses.write_report(Path(a.dir))}")
    return 0


def default_eval_dir(ck: Path, what: str) -> Path:
    """``flowdpt eval``'s default ``--out``: ``<run>/eval/<checkpoint>-<what>``, else ``eval-<checkpoint>-<what>``
    beside it; never inside it (a checkpoint folder is replaced whole when saved again)."""
    if ck.parent.name == "checkpoints":
        return ck.parent.parent / "eval" / f"{ck.name}-{what}"
    return ck.parent / f"eval-{ck.name}-{what}"
