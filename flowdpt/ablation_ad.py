"""``flowdpt ablate ad``: DPT against Algorithm Distillation (AD, Vintix I's model; model/ad.py) on the same data.

Stages, each skipped when its output exists (rerun the same command to resume a killed run):

1. ``collect``: CND histories of every task of ``--family`` into ``DIR/data``; not with ``--data DIR``, an
   existing dataset that holds the family (the demo's, say).
2. ``train``: AD and DPT from one config, one step budget, one batch size and one seed, on the family's
   training tasks; the only difference is ``model.layout`` (``ad`` | ``paper``). Into ``DIR/ad`` and
   ``DIR/dpt``. With ``--dpt CKPT`` the DPT arm is that checkpoint, and AD takes its training config (model,
   optimiser, batch, steps, seed, data) so that the budgets still match.
3. ``evaluate``: both arms in ``flowdpt eval``'s harness (evaluation jobs under ``DIR/eval/<arm>``) on the
   family's held-out tasks: online from an empty context over ``eval_episodes`` episodes, and offline with a
   demonstrator prompt of a full context (for AD a prefix its own transitions are appended to:
   inference/ad.py).
4. ``report``: ``DIR/ad.md`` and ``DIR/ad_online.png`` (normalised IQM per episode with 95 % CIs, one curve
   per arm) from ``DIR/ad.json`` alone: ``--stage report`` rebuilds them without running anything.

Both arms' heads are the flow head (the config's ``model.head``), so the comparison is DPT's query + context
against AD's chronological stream, not one head against another.
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Sequence

from .ablation import _cell, _finished_checkpoint, check_stages, collect_family, read_result, train_arm
from .data.format import write_json_atomic
from .errors import FlowDPTError

ARMS = ("dpt", "ad")
LAYOUTS = {"dpt": "paper", "ad": "ad"}
LABELS = {"dpt": "DPT", "ad": "AD"}
STAGES = ("collect", "train", "evaluate", "report")
# The budget when no --config is given: the head ablation's model with a context of three point-goal episodes.
DEFAULTS: dict[str, Any] = {
    "model": dict(n_layers=3, n_heads=4, d_model=96, d_ff=384, obs_emb=47, act_emb=47, rew_emb=2, context_len=60),
    "steps": 2000, "batch_size": 32, "collect_episodes": 200, "eval_episodes": 10, "eval_seeds": 5,
    "offline_episodes": 3,
}
LATE = 3  # the headline online score: the mean of the last LATE episodes (8-10 of 10)


def arm_config(arm: str, out: Path, *, family: str, data: Path, config: str | None, steps: int | None, seed: int,
               base: dict[str, Any] | None = None):
    """The training config of one arm: the same for both but for ``model.layout`` and the run directory.
    ``base``: a DPT checkpoint's training config for AD to copy (``--dpt``)."""
    from .training import TrainConfig
    if base is not None:
        cfg = TrainConfig.from_dict({k: v for k, v in base.items() if k not in ("model_type", "checksums")})
        cfg.model.groups = {}
        cfg.data.distinct_queries, cfg.data.independent_query = False, 0.0  # DPT query options
        cfg.steps = steps or cfg.steps
    else:
        cfg = TrainConfig.from_yaml(config or "demo")
        if config is None:
            for k, v in DEFAULTS["model"].items():
                setattr(cfg.model, k, v)
            cfg.batch_size = DEFAULTS["batch_size"]
        cfg.steps, cfg.seed = steps or DEFAULTS["steps"], seed
        cfg.data.tasks = f"{family}/*"
        cfg.data.root = str(data)
    cfg.model.layout = LAYOUTS[arm]
    cfg.out_dir = str(out / arm)
    cfg.save_every, cfg.log_every = max(cfg.steps // 4, 1), 50
    return cfg


def _jobs(tasks: Sequence[str], context_len: int, budget: dict[str, Any]):
    from .evaluation.conditions import condition_jobs
    return condition_jobs(tasks, ("online", "own"), prompt_size=context_len, episodes=budget["offline_episodes"],
                          seeds=budget["eval_seeds"], online_episodes=budget["eval_episodes"],
                          prompt_source="demonstrator")


def _summary(records: list[dict], seed: int) -> dict[str, Any]:
    """Online: the IQM curve per episode, the first and the last LATE episodes; offline: the prompted IQM."""
    from .evaluation.scores import aggregate, iqm_ci, iqm_episode_range, run_matrix, task_means
    online = [r for r in records if r["condition"] == "online"]
    offline = [r for r in records if r["condition"] == "own"]
    last = max(r["episode"] for r in online)
    first_late = max(1, last - LATE + 1)
    curve = aggregate(online, x="episode", seed=seed).curve
    return {"online": {"curve": {str(k): v.to_dict() for k, v in curve.items()},
                       "late": iqm_episode_range(online, first_late, last, seed=seed).to_dict(),
                       "late_episodes": [first_late, last],
                       "all": iqm_ci(run_matrix(online), seed=seed).to_dict(), "per_task": task_means(online)},
            "offline": {"iqm": iqm_ci(run_matrix(offline), seed=seed).to_dict(), "per_task": task_means(offline)}}


def run_ad_ablation(out: str | Path, *, family: str = "point-goal", dpt: str | None = None, data: str | None = None,
                    steps: int | None = None, seed: int = 0, config: str | None = None,
                    stages: Sequence[str] | None = None, workers: int = 1, progress: bool = True,
                    budget: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run the stages (all by default) and return ``ad.json``'s content; see the module docstring. ``budget``
    overrides entries of ``DEFAULTS`` other than the model (collection and evaluation sizes): the tests'
    micro runs."""
    from .tasks import select_tasks
    from .training.checkpoint import read_checkpoint_info, resolve_checkpoint
    out, stages = Path(out), check_stages(stages, STAGES)
    path = out / "ad.json"
    if stages == ["report"]:
        write_report(out)
        return json.loads(path.read_text())
    budget = {**DEFAULTS, **(budget or {})}
    base = None
    if dpt:
        dpt = str(resolve_checkpoint(dpt))
        base = read_checkpoint_info(dpt)[0]
        if (base.get("model") or {}).get("layout") == "ad":
            raise FlowDPTError(f"--dpt {dpt}: that is an AD checkpoint (model.layout: ad); give a DPT one")
        if config:
            raise FlowDPTError("--dpt and --config exclude each other: with --dpt, AD takes the DPT checkpoint's "
                               "training config")
    root = Path(data) if data else out / "data"
    cfgs = {a: arm_config(a, out, family=family, data=root, config=config, steps=steps, seed=seed, base=base)
            for a in ARMS}
    if base is not None:
        root = Path(cfgs["ad"].data.root)
    held = [t.name for t in select_tasks(f"{family}/*", split="test")]
    if not held:
        raise FlowDPTError(f"family {family!r} has no held-out tasks to evaluate on")
    n_steps, L = cfgs["ad"].steps, cfgs["ad"].model.context_len
    res: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
    key = {"family": family, "steps": n_steps, "seed": cfgs["ad"].seed, "config": config, "dpt": dpt,
           "data": str(root)}
    prev = res.get("config", {})
    if prev and {k: prev.get(k) for k in key} != key:
        raise FlowDPTError(f"{out} holds an AD ablation of {json.dumps({k: prev.get(k) for k in key})}; use another "
                           f"--out for {json.dumps(key)}")
    res["config"] = {**key, "held_out": held, "context_len": L, "budget": {k: v for k, v in budget.items()
                                                                             if k != "model"},
                     "train": {a: c.to_dict() for a, c in cfgs.items()}}
    if base is not None:
        res["config"]["train"]["dpt"] = {k: v for k, v in base.items() if k not in ("model_type", "checksums")}
    timings = res.setdefault("timings", {})
    arms = res.setdefault("arms", {a: {} for a in ARMS})

    def save():
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, res)

    if "collect" in stages and not data and base is None:
        collect_family(family, root, budget["collect_episodes"], seed, timings, progress)
        save()
    if dpt:
        arms["dpt"]["checkpoint"] = dpt
    if "train" in stages:
        for a in ARMS:
            if a == "ad" or not dpt:
                arms[a]["checkpoint"] = train_arm(out, a, cfgs[a], n_steps, f"{LABELS[a]} (layout "
                                                  f"{LAYOUTS[a]})", progress, timings)
        save()
    if "evaluate" in stages:
        from .evaluation.jobs import load_records, run_jobs
        jobs = _jobs(held, L, budget)
        for a in ARMS:
            ck = arms[a].get("checkpoint") or _finished_checkpoint(out, a, n_steps)
            if not ck:
                raise FlowDPTError(f"no finished {a} checkpoint under {out / a}: run the train stage first")
            arms[a]["checkpoint"] = ck
            print(f"[evaluate] {LABELS[a]}: {len(held)} held-out tasks online ({budget['eval_episodes']} episodes) "
                  f"and offline (demonstrator prompt of {L}), {budget['eval_seeds']} seeds", flush=True)
            t = time.perf_counter()
            run_jobs(ck, jobs, out / "eval" / a, workers=workers, device="cpu", seed0=seed, progress=progress)
            timings[f"evaluate_{a}_s"] = timings.get(f"evaluate_{a}_s", 0.0) + time.perf_counter() - t
            recs = load_records(out / "eval" / a, jobs)
            arms[a].update(_summary(recs, seed), records=recs)
        save()
    if "report" in stages:
        write_report(out)
    return res


# ---------------------------------------------------------------------------------------------- report
def _budget(t: dict[str, Any]) -> str:
    m = t["model"]
    return (f"{m['n_layers']} layers, d={m['d_model']}, context {m['context_len']}, {m['head']} head, "
            f"{t['steps']} steps x batch {t['batch_size']}, lr {t['optim']['lr']:g}, seed {t['seed']}")


def write_report(out: str | Path) -> Path:
    """``ad.md`` and ``ad_online.png`` from ``ad.json`` alone."""
    from .evaluation.plots import plot_online
    out = Path(out)
    res = read_result(out, "ad.json", "flowdpt ablate ad")
    c, arms, b = res["config"], res["arms"], res["config"]["budget"]
    lines = [f"# DPT against Algorithm Distillation on `{c['family']}`", "",
             f"Both arms on the same data ({c['data']}, the family's training tasks) with the same budget; the only "
             f"difference is `model.layout`" + (f" (DPT: the given checkpoint {c['dpt']}, AD trained with its "
                                                "config)" if c["dpt"] else "") + ":", ""]
    lines += [f"- {LABELS[a]} (`{c['train'][a]['model']['layout']}`): {_budget(c['train'][a])}" for a in ARMS]
    lines += ["", f"Evaluated in `flowdpt eval`'s harness on the {len(c['held_out'])} held-out tasks, "
              f"{b['eval_seeds']} seeds each: online from an empty context over {b['eval_episodes']} episodes, and "
              f"offline with a demonstrator prompt of {c['context_len']} transitions over {b['offline_episodes']} "
              "episodes (AD appends its own transitions after the prompt, as Vintix I does). Normalised score "
              "(raw - random) / (demonstrator - random); IQM over (task, seed) runs [95 % stratified-bootstrap CI].",
              ""]
    if all("online" in arms.get(a, {}) for a in ARMS):
        lo, hi = arms["ad"]["online"]["late_episodes"]
        curves = {LABELS[a]: arms[a]["online"]["curve"] for a in ARMS}
        plot_online(curves, out / "ad_online.png", title=f"{c['family']}: held-out tasks, online")
        lines += [f"| model | online ep 1 | online ep {lo}-{hi} | online, all episodes | offline, prompted |",
                  "|---|---|---|---|---|"]
        for a in ARMS:
            on = arms[a]["online"]
            lines.append(f"| {LABELS[a]} | {_cell(on['curve'].get('1'))} | {_cell(on['late'])} | {_cell(on['all'])} "
                         f"| {_cell(arms[a]['offline']['iqm'])} |")
        lines += ["", "![online IQM per episode](ad_online.png)", "",
                  "Per held-out task, mean normalised score online (all episodes) / offline:", "",
                  "| task | " + " | ".join(LABELS[a] for a in ARMS) + " |", "|---|" + "---|" * len(ARMS)]
        for t in c["held_out"]:
            lines.append(f"| {t} | " + " | ".join(
                f"{arms[a]['online']['per_task'].get(t, float('nan')):.2f} / "
                f"{arms[a]['offline']['per_task'].get(t, float('nan')):.2f}" for a in ARMS) + " |")
        lines.append("")
    t = res.get("timings", {})
    if t:
        lines += ["Wall time: " + ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in t.items()) + ".", ""]
    md = out / "ad.md"
    md.write_text("\n".join(lines))
    return md
