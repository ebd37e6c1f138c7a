"""The ``flowdpt`` command line: tasks, collect, data, model, train, eval, analyze, ablate, demo, bench, convert."""
from __future__ import annotations

import argparse
import json
import sys
import warnings
from typing import Sequence

from .console import print_table
from .errors import FlowDPTError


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
    with warnings.catch_warnings(record=True) as caught:  # shown as one plain line each, not with source lines
        warnings.simplefilter("always", UserWarning)
        rows = collect(a.tasks, a.out, cfg, plugins=tuple(a.plugin or ()), shard=a.shard)
    for w in caught:
        if issubclass(w.category, UserWarning) and str(w.message).startswith("collect:"):
            print(f"warning: {w.message}", file=sys.stderr)
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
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


def cmd_data_merge(a) -> int:
    from .data.check import merge_datasets
    n = merge_datasets(a.out, a.sources, move=a.move)
    print(f"merged {n} task(s) into {a.out}")
    return 0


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
    c.add_argument("--shard", help="K/N: collect only the K-th of N disjoint slices of the task list")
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

    _add_model_commands(sub)
    return p


def _add_model_commands(sub) -> None:
    """Model-side commands; their modules (and torch) are imported only when one runs."""
    m = sub.add_parser("model", help="model tools").add_subparsers(dest="sub", required=True)
    ms = m.add_parser("summary", help="parameter count of a preset or checkpoint")
    ms.add_argument("--preset", default="paper")
    ms.add_argument("--checkpoint")
    ms.add_argument("--groups", type=int, default=36, help="number of task groups to count (paper: 36)")
    ms.add_argument("--obs-dim", type=int, default=39)
    ms.add_argument("--act-dim", type=int, default=4)
    ms.set_defaults(fn=cmd_model_summary)

    t = sub.add_parser("train", help="train a FlowDPT (torchrun for several processes)")
    t.add_argument("--config", help="YAML with TrainConfig fields (model/data/optim sections)")
    t.add_argument("--data", help="dataset directory (data.root)")
    t.add_argument("--out", help="run directory (out_dir)")
    t.add_argument("--preset", help="model preset: tiny, small, paper")
    t.add_argument("--steps", type=int)
    t.add_argument("--batch-size", type=int)
    t.add_argument("--lr", type=float)
    t.add_argument("--context-len", type=int)
    t.add_argument("--device")
    t.add_argument("--seed", type=int)
    t.add_argument("--obs-norm", choices=["task", "group", "none"])
    t.add_argument("--resume", action="store_true", help="continue from the run directory's latest checkpoint")
    t.add_argument("--fresh", action="store_true", help="replace the run already in --out instead of refusing")
    t.add_argument("--no-progress", action="store_true")
    t.set_defaults(fn=cmd_train)

    e = sub.add_parser("eval", help="evaluate a checkpoint online or offline on real environments")
    e.add_argument("checkpoint", help="a checkpoint or run directory, or `merge` to merge sharded results")
    e.add_argument("dirs", nargs="*", help="with `merge`: the evaluation directories of the shards")
    e.add_argument("--tasks", default="test", help="globs, or train / test / all")
    e.add_argument("--mode", choices=["online", "offline"], default="online")
    e.add_argument("--episodes", type=int, default=10)
    e.add_argument("--seeds", type=int, default=5)
    e.add_argument("--prompt-size", type=int, action="append", help="offline prompt size (repeatable)")
    e.add_argument("--prompt-source", choices=["dataset", "demonstrator"], default="demonstrator",
                   help="demonstrator: its rollouts; dataset: the end of the task's history in --data")
    e.add_argument("--data", help="dataset directory for --prompt-source dataset")
    e.add_argument("--out", default=None, help="output directory (default: <checkpoint>/eval-<mode>)")
    e.add_argument("--device", default="auto")
    e.add_argument("--steps", type=int, help="Heun steps (default: the checkpoint's, 32)")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--other-prompt", action="store_true",
                   help="offline: also run each task with another task's prompt (same group) and report the "
                        "context gain, own - other")
    e.add_argument("--empty-context", action="store_true",
                   help="offline: also run each task with an empty context (the query alone) and report the "
                        "context gain, own - empty")
    e.add_argument("--policy", choices=["model", "retrieval"], default="model",
                   help="retrieval: no model, the nearest prompt state's action (REGENT's Retrieve and Play "
                        "baseline; offline only): what copying the prompt alone scores")
    e.add_argument("--retrieval-lambda", type=float, default=0.0,
                   help="> 0: mix the model's action with the nearest prompt state's, weight exp(-lambda d/d_max) "
                        "(REGENT's interpolation; 0: the model alone)")
    e.add_argument("--prompt-select", choices=["auto", "last", "nearest"], default="auto",
                   help="of a prompt longer than the context, the model sees its last transitions, or at every "
                        "step the ones nearest the observation (REGENT's retrieved context); auto: nearest for "
                        "the groups the checkpoint was trained on retrieved contexts, last elsewhere")
    e.add_argument("--workers", type=int, default=1, help="batches of tasks evaluated in parallel processes")
    e.add_argument("--batch-tasks", type=int, default=16,
                   help="tasks of one group stepped together through one forward per step (1: one at a time)")
    e.add_argument("--shard", help="K/N: run only the K-th of N disjoint slices of the jobs (then `eval merge`)")
    e.set_defaults(fn=cmd_eval)

    an = sub.add_parser("analyze", help="the paper's analyses of a checkpoint: prompt sweep, online curves, "
                                        "action-belief contraction (JSON + PNG + report.md)")
    an.add_argument("checkpoint", help="a checkpoint or run directory, or `report` to rebuild DIR/report.md")
    an.add_argument("--out", required=True, help="the report directory")
    an.add_argument("--analysis", action="append", choices=["prompt-sweep", "online", "belief"],
                    help="which (repeatable; default: all three)")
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

    r = sub.add_parser("reproduce", help="collect -> train -> evaluate -> report for a recipe (resumable)")
    r.add_argument("--recipe", default="cpu", help="a shipped recipe (cpu, paper, smoke) or a YAML path")
    r.add_argument("--out", help="output directory (data/, train/, eval/, results.json, report.md)")
    r.add_argument("--stage", action="append", choices=["collect", "train", "evaluate", "report"],
                   help="run only this stage (repeatable); default: all four")
    r.add_argument("--dry-run", action="store_true", help="print the plan and the expected time; run nothing")
    r.add_argument("--workers", type=int, help="evaluation processes (default: the recipe's)")
    r.add_argument("--shard", help="K/N: evaluate only the K-th of N slices of the jobs (a SLURM array)")
    r.add_argument("--no-progress", action="store_true")
    r.add_argument("--suites", help="A[,B]: run only these suites; one the recipe does not name gets the default "
                                    "budget (a plugin family with a shipped recipe's settings)")
    r.set_defaults(fn=cmd_reproduce)

    ab = sub.add_parser("ablate", help="ablations as one command: train the variants alike, evaluate, report")
    ab.add_argument("what", choices=["head", "ad"], help="head: the flow head against the Gaussian head; ad: DPT "
                                                         "against Algorithm Distillation on the same data")
    ab.add_argument("--family", help="the task family (default: detour, the multimodal one, for head; point-goal "
                                     "for ad)")
    ab.add_argument("--out", required=True, help="the ablation directory (data/, one run dir per arm, eval/, "
                                                 "the report's JSON, markdown and PNGs)")
    ab.add_argument("--steps", type=int, help="training steps of each arm (default: the ablation's budget)")
    ab.add_argument("--seed", type=int, default=0)
    ab.add_argument("--config", help="a TrainConfig YAML or shipped name used for both arms (default: the "
                                     "ablation's small model)")
    ab.add_argument("--dpt", metavar="CKPT", help="ad: the DPT arm is this checkpoint; AD is trained with its "
                                                  "training config (data, model, batch, steps, seed)")
    ab.add_argument("--data", metavar="DIR", help="ad: an existing dataset holding the family (no collection)")
    ab.add_argument("--stage", action="append", choices=["collect", "train", "evaluate", "belief", "report"],
                    help="run only this stage (repeatable; default: all; `report` alone rebuilds the report "
                         "from the JSON; belief: head only)")
    ab.add_argument("--workers", type=int, default=1, help="evaluation processes")
    ab.add_argument("--no-progress", action="store_true")
    ab.set_defaults(fn=cmd_ablate)

    d = sub.add_parser("demo", help="the end-to-end demo: collect, train tiny, evaluate held-out tasks")
    d.add_argument("--out", default="runs/demo")
    d.add_argument("--quick", action="store_true", help="a 2-minute smoke version (thresholds not enforced)")
    d.add_argument("--steps", type=int, help="training steps (default: the demo's budget)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--layout", choices=["paper", "cached"], default="paper",
                   help="the model layout (cached: the context's keys and values are kept between actions, "
                        "and each training query copy has a query state of its own)")
    d.set_defaults(fn=cmd_demo)

    dm = sub.add_parser("demonstrators", help="trained demonstrators").add_subparsers(dest="sub", required=True)
    dt = dm.add_parser("train", help="train a demonstrator (Stable-Baselines3; PPO in JAX for kinetix/<level>) "
                                     "and export its actor")
    dt.add_argument("--env", required=True, help="a Gymnasium id with a recipe, e.g. Hopper-v4, or a Kinetix task, "
                                                 "e.g. kinetix/s-h0-weak-thrust-v1")
    dt.add_argument("--steps", type=int, help="environment steps (default: the env's recipe)")
    dt.add_argument("--algo", choices=["sac", "td3", "ppo"], help="default: the env's recipe")
    dt.add_argument("--seed", type=int, default=0)
    dt.add_argument("--out", help="default: runs/demonstrators/<env>")
    dt.add_argument("--eval-every", type=int, help="environment steps between evaluations (default 10000; Kinetix: "
                                                   "every 5 PPO updates)")
    dt.add_argument("--eval-episodes", type=int, default=5)
    dt.add_argument("--resume", action="store_true",
                    help="continue from <out>/sb3_model.zip (Kinetix: <out>/ppo_state.msgpack)")
    dt.set_defaults(fn=cmd_demonstrators_train)

    bn = sub.add_parser("bench", help="training and inference throughput")
    bn.add_argument("--quick", action="store_true")
    bn.add_argument("--device", default="auto")
    bn.add_argument("--json", help="also write the numbers to this file")
    bn.add_argument("--eval", metavar="CKPT", help="instead: evaluation actions/s in real environments with this "
                                                   "checkpoint, one task at a time against batched across tasks")
    bn.add_argument("--eval-tasks", default="all", help="with --eval: task globs, or train / test / all")
    bn.add_argument("--layouts", action="store_true", help="instead: per-action latency and FLOPs of the paper "
                                                         "and the cached-context layouts")
    bn.add_argument("--action", metavar="CKPT", help="instead: load this checkpoint (peak RSS against its weights) "
                                                     "and time one online action with a full context")
    bn.add_argument("--context", type=int, help="with --action: the context length (default: the checkpoint's)")
    bn.set_defaults(fn=cmd_bench)

    cv = sub.add_parser("convert", help="convert checkpoints to and from the authors' release").add_subparsers(
        dest="sub", required=True)
    cf = cv.add_parser("from-authors", help="the authors' checkpoint dir (model.pth, config.json, metadata.json) "
                                            "-> a flowdpt checkpoint")
    cf.add_argument("dir")
    cf.add_argument("--out", required=True, help="the flowdpt checkpoint directory to write")
    cf.set_defaults(fn=cmd_convert_from)
    ct = cv.add_parser("to-authors", help="a flowdpt checkpoint -> the authors' checkpoint layout")
    ct.add_argument("checkpoint")
    ct.add_argument("--out", required=True, help="the directory to write model.pth, config.json, metadata.json to")
    ct.set_defaults(fn=cmd_convert_to)


def cmd_demonstrators_train(a) -> int:
    if a.env.startswith("kinetix/"):
        from .demonstrators.ppo_jax import PPOConfig, train_kinetix_demonstrator
        if a.algo not in (None, "ppo"):
            raise FlowDPTError(f"Kinetix demonstrators are trained with PPO in JAX, not {a.algo!r}")
        cfg = PPOConfig(seed=a.seed)
        cfg.steps = a.steps or cfg.steps
        cfg.eval_every = max(1, round(a.eval_every / cfg.batch)) if a.eval_every else cfg.eval_every
        path = train_kinetix_demonstrator(a.env, a.out or f"runs/demonstrators/{a.env}", cfg=cfg, resume=a.resume)
    else:
        from .demonstrators.train import train_demonstrator
        path = train_demonstrator(a.env, a.out or f"runs/demonstrators/{a.env}", steps=a.steps, seed=a.seed,
                                  algo=a.algo, eval_every=a.eval_every or 10_000, eval_episodes=a.eval_episodes,
                                  resume=a.resume)
    print(f"best actor: {path} (log: {path.parent / 'train_log.json'})")
    return 0


def cmd_model_summary(a) -> int:
    import torch
    from .model import FlowDPT, preset
    if a.checkpoint:
        from .training import load_checkpoint
        model = load_checkpoint(a.checkpoint)[0]
        groups = len(model.cfg.groups)
    else:
        groups = {f"group{i}": [a.obs_dim, a.act_dim] for i in range(a.groups)}
        with torch.device("meta"):
            model = FlowDPT(preset(a.preset, groups=groups))
        groups = a.groups
    total, core = model.num_params(), model.num_params(exclude_groups=True)
    per_group = (total - core) / max(groups, 1)
    cfg = model.cfg
    print(f"layers {cfg.n_layers}  heads {cfg.n_heads}  d_model {cfg.d_model}  d_ff {cfg.d_ff}  "
          f"context {cfg.context_len}  emb obs/act/rew {cfg.obs_emb}/{cfg.act_emb}/{cfg.rew_emb}")
    print(f"transformer + BOS: {core:,}")
    print(f"per group (encoders + {cfg.head} head): {per_group:,.0f} x {groups} groups")
    print(f"total: {total:,}")
    if not a.checkpoint and a.preset == "paper":
        print(f"paper: 928,053,513 -> ratio {total / 928_053_513:.4f}")
    return 0


def cmd_train(a) -> int:
    from .model import preset
    from .training import TrainConfig, train
    cfg = TrainConfig.from_yaml(a.config) if a.config else TrainConfig()
    if a.preset:
        groups = cfg.model.groups
        cfg.model = preset(a.preset, groups=groups)
    if a.context_len:
        cfg.model.context_len = a.context_len
    for k, v in (("root", a.data), ("obs_norm", a.obs_norm)):
        if v is not None:
            setattr(cfg.data, k, v)
    for k, v in (("out_dir", a.out), ("steps", a.steps), ("batch_size", a.batch_size), ("device", a.device),
                 ("seed", a.seed)):
        if v is not None:
            setattr(cfg, k, v)
    if a.lr is not None:
        cfg.optim.lr = a.lr
    path = train(cfg, resume=a.resume, progress=not a.no_progress, fresh=a.fresh)
    if path:
        print(f"checkpoint: {path}")
    return 0


def cmd_eval(a) -> int:
    from pathlib import Path
    from .evaluation.evaluate import select_checkpoint_tasks, write_results
    from .evaluation.jobs import load_records, run_jobs
    from .training.checkpoint import read_checkpoint_info
    if a.checkpoint == "merge" and not Path("merge").exists():
        return cmd_eval_merge(a)
    config, metadata, ck = read_checkpoint_info(a.checkpoint)
    tasks = select_checkpoint_tasks(metadata, a.tasks)
    if isinstance(config.get("converted_from"), dict):  # the authors' weights on flowdpt's envs
        from .interop import layout_warning
        for t in tasks:
            w = layout_warning(t, metadata[t])
            if w:
                print(f"warning: {w}", file=sys.stderr)
    from .evaluation.conditions import condition_jobs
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
    # beside the checkpoint, not in it: a checkpoint folder is replaced whole when it is saved again
    out = Path(a.out) if a.out else ck.parent / f"eval-{ck.name}-{a.mode}{suffix}"
    done = run_jobs(ck, jobs, out, workers=a.workers, data=a.data, device=a.device, seed0=a.seed,
                    plugins=tuple(a.plugin or ()), steps=a.steps, batch_tasks=a.batch_tasks, shard=a.shard,
                    policy=a.policy, retrieval_lambda=a.retrieval_lambda, prompt_select=a.prompt_select)
    print(f"{done['done']} job(s) run, {done['skipped']} already done -> {out / 'jobs'}")
    if a.shard:
        print(f"shard {a.shard} done; once every shard has run: flowdpt eval merge --mode {a.mode} --out OUT "
              f"DIR [DIR ...]")
        return 0
    records = load_records(out, jobs)
    controls = ("other", "empty")
    own = [r for r in records if r.get("condition") not in controls]
    res = write_results(out, own, a.mode, {k: v for k, v in vars(a).items() if k != "fn"})
    _print_eval(res, a.mode, out)
    if any(r.get("condition") in controls for r in records):
        from .data.format import write_json_atomic
        from .evaluation.report import context_gain_table
        res["context_gain"] = context_gain_table(own, records)
        for c in controls:
            res[f"records_{c}"] = [r for r in records if r.get("condition") == c]
        write_json_atomic(out / "results.json", res)
        print("context gain (mean normalised score with the task's own prompt minus with another task's prompt, "
              "and minus with an empty context):")
        cols = ["task", "own"] + [k for k in ("other", "empty", "gain_other", "gain_empty")
                                  if any(k in g for g in res["context_gain"].values())]
        print_table([{"task": t, **g} for t, g in res["context_gain"].items()], cols)
    return 0


def cmd_analyze(a) -> int:
    import time
    from pathlib import Path
    from .evaluation import analyses
    from .evaluation.evaluate import select_checkpoint_tasks
    from .training.checkpoint import read_checkpoint_info
    out = Path(a.out)
    if a.checkpoint == "report" and not Path("report").exists():
        print(f"report: {analyses.write_report(out)}")
        return 0
    out.mkdir(parents=True, exist_ok=True)
    config, metadata, ck = read_checkpoint_info(a.checkpoint)
    L = int(config["model"]["context_len"])
    test = select_checkpoint_tasks(metadata, a.tasks)
    common = dict(seeds=a.seeds, source=a.prompt_source, data=a.data, workers=a.workers, seed0=a.seed,
                  plugins=tuple(a.plugin or ()))
    for name in a.analysis or analyses.ANALYSES:
        t0 = time.perf_counter()
        if name == "prompt-sweep":
            res = analyses.prompt_sweep(ck, test, out / "prompt-sweep", context_len=L, episodes=a.episodes or 2,
                                        **common)
        elif name == "online":
            train = select_checkpoint_tasks(metadata, a.train_tasks)
            res = analyses.online_curves(ck, train, test, out / "online", context_len=L,
                                         episodes=a.episodes or 10, **common)
        else:
            from .inference import Agent
            tasks = select_checkpoint_tasks(metadata, a.belief_tasks) if a.belief_tasks else test[:2]
            res = analyses.belief(Agent.load(ck, device="cpu", seed=a.seed), tasks, source=a.prompt_source,
                                  data=a.data, seed=a.seed)
        res["wall_s"] = time.perf_counter() - t0
        print(f"{name}: {res['wall_s']:.0f} s -> {analyses.save(out, res)}")
    print(f"report: {analyses.write_report(out)}")
    return 0


def cmd_eval_merge(a) -> int:
    from pathlib import Path
    from .evaluation.evaluate import write_results
    from .evaluation.jobs import load_records
    from .errors import FlowDPTError
    if not a.dirs or not a.out:
        raise FlowDPTError("usage: flowdpt eval merge --mode MODE --out OUT DIR [DIR ...]")
    records = [r for r in load_records(a.dirs) if r.get("mode") == a.mode]
    if not records:
        raise FlowDPTError(f"no {a.mode} job results under {', '.join(a.dirs)} (expected <dir>/jobs/*.json)")
    out = Path(a.out)
    res = write_results(out, records, a.mode, {"merged_from": a.dirs})
    _print_eval(res, a.mode, out)
    return 0


def _print_eval(res, mode: str, out) -> None:
    x = "episode" if mode == "online" else "prompt_size"
    rows = [{x: c[x], "iqm": c["iqm"], "ci_low": c["low"], "ci_high": c["high"]}
            for c in res["summary"]["overall"]["curve"]]
    print_table(rows, [x, "iqm", "ci_low", "ci_high"])
    per = [{"task": t, "mean_normalized": s["mean"]} for t, s in res["summary"]["overall"]["per_task"].items()]
    print_table(per, ["task", "mean_normalized"])
    print(f"results: {out / 'results.json'}  plot: {out / (mode + '.png')}")


def cmd_reproduce(a) -> int:
    from .reproduce.recipe import Recipe
    recipe = Recipe.load(a.recipe)
    if a.suites is not None:
        recipe = recipe.only_suites(a.suites)
    if a.dry_run:
        from .reproduce.plan import plan, print_plan
        print_plan(plan(recipe))
        return 0
    if not a.out:
        from .errors import FlowDPTError
        raise FlowDPTError("flowdpt reproduce needs --out DIR (or --dry-run)")
    from .reproduce.pipeline import run
    return run(recipe, a.out, a.stage, workers=a.workers, shard=a.shard, plugins=tuple(a.plugin or ()),
               progress=not a.no_progress)


def cmd_demo(a) -> int:
    from .demo import run_demo
    return run_demo(a.out, quick=a.quick, steps=a.steps, seed=a.seed, layout=a.layout)


def cmd_ablate(a) -> int:
    from pathlib import Path
    if a.what == "ad":
        return _ablate_ad(a)
    if a.dpt or a.data:
        raise FlowDPTError("--dpt and --data belong to `flowdpt ablate ad`")
    from .ablation import run_head_ablation
    res = run_head_ablation(a.family or "detour", a.out, steps=a.steps, seed=a.seed, config=a.config,
                            stages=a.stage, workers=a.workers, progress=not a.no_progress)
    acc = res.get("acceptance")
    if acc:
        print(f"prompted IQM: flow {acc['flow_iqm']:.3f}, gaussian {acc['gaussian_iqm']:.3f}, difference "
              f"{acc['difference']:+.3f} (margin {acc['margin']:+.2f}: {'passed' if acc['passed'] else 'not met'})")
    if (Path(a.out) / "ablation.md").exists():
        print(f"report: {Path(a.out) / 'ablation.md'}")
    return 0


def _ablate_ad(a) -> int:
    import time
    from pathlib import Path
    from .ablation_ad import LABELS, run_ad_ablation
    t = time.perf_counter()
    res = run_ad_ablation(a.out, family=a.family or "point-goal", dpt=a.dpt, data=a.data, steps=a.steps,
                          seed=a.seed, config=a.config, stages=a.stage, workers=a.workers,
                          progress=not a.no_progress)
    for arm, r in res.get("arms", {}).items():
        if "online" in r:
            lo, hi = r["online"]["late_episodes"]
            late, off = r["online"]["late"], r["offline"]["iqm"]
            print(f"{LABELS[arm]}: online IQM episodes {lo}-{hi} {late['iqm']:.3f} [{late['low']:.3f}, "
                  f"{late['high']:.3f}], offline prompted {off['iqm']:.3f} [{off['low']:.3f}, {off['high']:.3f}]")
    if (Path(a.out) / "ad.md").exists():
        print(f"report: {Path(a.out) / 'ad.md'} ({time.perf_counter() - t:.0f} s)")
    return 0


def cmd_convert_from(a) -> int:
    from .interop import from_authors
    print("\n".join(from_authors(a.dir, a.out).lines()))
    return 0


def cmd_convert_to(a) -> int:
    from .interop import to_authors
    print("\n".join(to_authors(a.checkpoint, a.out).lines()))
    return 0


def cmd_bench(a) -> int:
    from .bench import run_bench
    return run_bench(quick=a.quick, device=a.device, json_path=a.json, eval_checkpoint=a.eval,
                     eval_tasks=a.eval_tasks, layouts=a.layouts, action_checkpoint=a.action, context=a.context)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        from .tasks import load_plugins
        load_plugins(args.plugin or ())  # also $FLOWDPT_PLUGINS and entry points, for every command
        return int(args.fn(args) or 0)
    except FlowDPTError as e:
        print(f"flowdpt: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("flowdpt: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
