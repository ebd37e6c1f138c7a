"""``flowdpt ablate head``: the paper's action-head ablation as one command, flow head against Gaussian head.

Stages, each skipped when its output exists (rerun the same command to resume a killed run):

1. ``collect``: CND histories of every task of ``--family`` into ``DIR/data`` (``flowdpt collect``'s API).
2. ``train``: two models with one config, one step budget and one seed; the only difference is ``model.head``
   (``flow``: rectified flow decoded with Heun; ``gaussian``: a diagonal Gaussian trained by likelihood).
   Into ``DIR/flow`` and ``DIR/gaussian``; a killed run resumes from its latest checkpoint.
3. ``evaluate``: both offline on the family's held-out tasks with a demonstrator prompt of a full context (and,
   as the control that the prompt matters, an empty context), as evaluation jobs under ``DIR/eval/<head>``.
4. ``belief``: for each head, action samples at the decision state (the start state, where the demonstrator's
   action is bimodal on ``detour``) of each held-out task, with no context and with the full prompt.
5. ``report``: ``DIR/ablation.md`` and PNGs (IQM with 95 % CIs per head; the belief panels) from
   ``DIR/ablation.json`` alone: ``--stage report`` rebuilds them without running anything.

Why a command of its own rather than an ``analyze`` analysis: ``analyze`` reads one trained checkpoint, and
this trains two. The default budget (``DEFAULTS``) is sized for a 2-core CPU, a smaller model than ``tiny``
with a context of three ``detour`` episodes, and it is what the acceptance of the ablation was set against.
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .data.format import write_json_atomic
from .errors import FlowDPTError

HEADS = ("flow", "gaussian")
STAGES = ("collect", "train", "evaluate", "belief", "report")
# The budget when no --config is given: the tiny preset's optimiser, a 3-layer d=96 model, 3 episodes of context.
DEFAULTS: dict[str, Any] = {
    "model": dict(n_layers=3, n_heads=4, d_model=96, d_ff=384, obs_emb=47, act_emb=47, rew_emb=2, context_len=48),
    "steps": 4000, "batch_size": 32, "collect_episodes": 200, "eval_episodes": 3, "eval_seeds": 5,
    "belief_samples": 200,
}
MARGIN = 0.2  # the acceptance: flow IQM >= Gaussian IQM + MARGIN on the held-out tasks, offline prompted


def head_config(head: str, out: Path, *, config: str | None, steps: int, seed: int):
    """The training config of one head: identical for both heads but for ``model.head`` and the run dir."""
    from .training import TrainConfig
    cfg = TrainConfig.from_yaml(config or "demo")
    if config is None:
        for k, v in DEFAULTS["model"].items():
            setattr(cfg.model, k, v)
        cfg.batch_size = DEFAULTS["batch_size"]
    cfg.model.head = head
    cfg.steps, cfg.seed = steps, seed
    cfg.data.root, cfg.out_dir = str(out / "data"), str(out / head)
    cfg.save_every, cfg.log_every = max(steps // 4, 1), 50
    return cfg


def _done_path(out: Path, head: str) -> Path:
    return out / head / "ablation_done.json"


def _finished_checkpoint(out: Path, head: str, steps: int) -> str | None:
    """The head's final checkpoint when its training finished at ``steps`` (a marker written after training)."""
    p = _done_path(out, head)
    if not p.exists():
        return None
    d = json.loads(p.read_text())
    return d["checkpoint"] if d.get("steps") == steps and Path(d["checkpoint"]).exists() else None


def check_stages(stages: Sequence[str] | None, known: Sequence[str]) -> list[str]:
    """The stages asked for (all of ``known`` when None), each checked against ``known``."""
    stages = list(stages or known)
    bad = [s for s in stages if s not in known]
    if bad:
        raise FlowDPTError(f"unknown stage(s) {bad}; expected some of {', '.join(known)}")
    return stages


def collect_family(family: str, root: Path, episodes: int, seed: int, timings: dict[str, float],
                   progress: bool = True) -> None:
    """CND histories of every task of ``family`` into ``root`` (complete tasks are skipped), timed."""
    from .collection import CollectConfig, collect
    t = time.perf_counter()
    print(f"[collect] {family}/* -> {root} ({episodes} episodes per history; complete tasks are skipped)", flush=True)
    collect(f"{family}/*", root, CollectConfig(episodes=episodes, seed=seed), progress=progress)
    timings["collect_s"] = timings.get("collect_s", 0.0) + time.perf_counter() - t


def train_arm(out: Path, name: str, cfg, steps: int, what: str, progress: bool, timings: dict[str, float]) -> str:
    """Train one arm of an ablation into ``out / name`` unless its marker says it finished at ``steps`` (a
    killed run resumes from its latest checkpoint); returns its final checkpoint."""
    from .training import train
    ck = _finished_checkpoint(out, name, steps)
    if ck:
        print(f"[train] {name}: done ({ck})", flush=True)
        return ck
    print(f"[train] {what}, {steps} steps, seed {cfg.seed} -> {out / name}", flush=True)
    t = time.perf_counter()
    ck = str(train(cfg, resume=True, progress=progress))
    timings[f"train_{name}_s"] = timings.get(f"train_{name}_s", 0.0) + time.perf_counter() - t
    write_json_atomic(_done_path(out, name), {"checkpoint": ck, "steps": steps})
    return ck


def _eval_jobs(tasks: Sequence[str], context_len: int, episodes: int, seeds: int):
    from .evaluation.conditions import condition_jobs
    return condition_jobs(tasks, ("own", "empty"), prompt_size=context_len, episodes=episodes, seeds=seeds,
                          prompt_source="demonstrator")


def _summary(records: list[dict], seed: int) -> dict[str, Any]:
    from .evaluation.scores import iqm_ci, run_matrix, task_means
    out = {}
    for cond in ("own", "empty"):
        rs = [r for r in records if r.get("condition") == cond]
        out[cond] = {"iqm": iqm_ci(run_matrix(rs), seed=seed).to_dict(), "per_task": task_means(rs)}
    return out


def decision_state_stats(actions: np.ndarray, params: dict[str, Any], start: Sequence[float],
                         step_size: float) -> dict[str, float]:
    """Of actions sampled at the start state: the share whose step hits the obstacle, and the shares going
    round its left and its right (the lateral sign relative to the start-obstacle direction)."""
    from .tasks.detour import segment_hits_disk
    a = np.clip(np.asarray(actions, np.float64).reshape(-1, 2), -1.0, 1.0)
    a = a / np.maximum(1.0, np.linalg.norm(a, axis=1, keepdims=True))
    p, c = np.asarray(start, np.float64), np.asarray(params["obstacle"], np.float64)
    u = (c - p) / np.linalg.norm(c - p)
    lateral = a @ np.array([-u[1], u[0]])
    hit = np.array([segment_hits_disk(p, p + step_size * x, c, params["obstacle_radius"]) for x in a])
    return {"hit_share": float(hit.mean()), "left_share": float((lateral > 0).mean()),
            "right_share": float((lateral < 0).mean())}


def _belief(checkpoint: str, tasks: Sequence[str], context_len: int, samples: int, seed: int) -> dict[str, Any]:
    """Samples at each task's start state (``analyses.belief``'s first query is the reset observation)."""
    from .evaluation.analyses import belief
    from .inference import Agent
    from .tasks import get_task
    res = belief(Agent.load(checkpoint, device="cpu", seed=seed), tasks, sizes=(0, context_len), samples=samples,
                 queries=1, seed=seed)
    for name, t in res["tasks"].items():
        task = get_task(name)
        t["params"] = task.params  # the report draws the obstacle from the JSON alone
        q = t["queries"][0]
        for k, v in q["by_size"].items():
            if "obstacle" in task.params:
                v.update(decision_state_stats(np.asarray(v["actions"]), task.params, q["observation"],
                                              task.params["step_size"]))
    return res


def run_head_ablation(family: str, out: str | Path, *, steps: int | None = None, seed: int = 0,
                      config: str | None = None, stages: Sequence[str] | None = None, workers: int = 1,
                      progress: bool = True, budget: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run the stages (all by default) and return ``ablation.json``'s content; see the module docstring.
    ``budget`` overrides entries of ``DEFAULTS`` other than the model (collection episodes, evaluation
    episodes and seeds, belief samples): the tests' micro runs."""
    from .tasks import select_tasks
    out, stages = Path(out), check_stages(stages, STAGES)
    path = out / "ablation.json"
    if stages == ["report"]:
        write_report(out)
        return json.loads(path.read_text())
    budget = {**DEFAULTS, **(budget or {})}
    steps = int(steps or budget["steps"])
    res: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
    prev = res.get("config", {})
    if prev and (prev.get("family"), prev.get("steps"), prev.get("seed"), prev.get("config")) != \
            (family, steps, seed, config):
        raise FlowDPTError(f"{out} holds an ablation of family {prev.get('family')!r}, {prev.get('steps')} steps, "
                           f"seed {prev.get('seed')}, config {prev.get('config')!r}; use another --out for "
                           f"family {family!r}, {steps} steps, seed {seed}, config {config!r}")
    held = [t.name for t in select_tasks(f"{family}/*", split="test")]
    if not held:
        raise FlowDPTError(f"family {family!r} has no held-out tasks to evaluate on")
    cfgs = {h: head_config(h, out, config=config, steps=steps, seed=seed) for h in HEADS}
    L = cfgs["flow"].model.context_len
    episodes, seeds = budget["eval_episodes"], budget["eval_seeds"]
    res["config"] = {"family": family, "steps": steps, "seed": seed, "config": config, "held_out": held,
                     "collect_episodes": budget["collect_episodes"], "eval_episodes": episodes,
                     "eval_seeds": seeds, "context_len": L, "prompt_source": "demonstrator", "margin": MARGIN,
                     "train": {h: c.to_dict() for h, c in cfgs.items()}}
    timings = res.setdefault("timings", {})
    heads = res.setdefault("heads", {h: {} for h in HEADS})

    def save():
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, res)

    if "collect" in stages:
        collect_family(family, out / "data", budget["collect_episodes"], seed, timings, progress)
        save()
    if "train" in stages:
        for h in HEADS:
            heads[h]["checkpoint"] = train_arm(out, h, cfgs[h], steps, f"{h} head", progress, timings)
        save()
    for h in HEADS:
        if ("evaluate" in stages or "belief" in stages) and not heads[h].get("checkpoint"):
            ck = _finished_checkpoint(out, h, steps)
            if not ck:
                raise FlowDPTError(f"no finished {h}-head checkpoint under {out / h}: run the train stage first")
            heads[h]["checkpoint"] = ck
    if "evaluate" in stages:
        from .evaluation.jobs import load_records, run_jobs
        jobs = _eval_jobs(held, L, episodes, seeds)
        for h in HEADS:
            print(f"[evaluate] {h} head: {len(held)} held-out tasks offline, demonstrator prompt of {L} and an "
                  f"empty context, {episodes} episodes x {seeds} seeds", flush=True)
            t = time.perf_counter()
            run_jobs(heads[h]["checkpoint"], jobs, out / "eval" / h, workers=workers, device="cpu", seed0=seed,
                     progress=progress)
            timings[f"evaluate_{h}_s"] = timings.get(f"evaluate_{h}_s", 0.0) + time.perf_counter() - t
            recs = load_records(out / "eval" / h, jobs)
            heads[h]["offline"] = _summary(recs, seed)
            heads[h]["records"] = recs
        save()
    if "belief" in stages:
        for h in HEADS:
            print(f"[belief] {h} head: {budget['belief_samples']} action samples at the start state of each "
                  f"held-out task", flush=True)
            t = time.perf_counter()
            heads[h]["belief"] = _belief(heads[h]["checkpoint"], held, L, budget["belief_samples"], seed)
            timings[f"belief_{h}_s"] = time.perf_counter() - t
        save()
    if all("offline" in heads[h] for h in HEADS):
        f, g = (heads[h]["offline"]["own"]["iqm"]["iqm"] for h in HEADS)
        res["acceptance"] = {"flow_iqm": f, "gaussian_iqm": g, "difference": f - g, "margin": MARGIN,
                             "passed": bool(f >= g + MARGIN)}
        save()
    if "report" in stages:
        write_report(out)
    return res


# ---------------------------------------------------------------------------------------------- report
def read_result(out: Path, name: str, command: str) -> dict:
    """An ablation's saved JSON, which its report is rebuilt from; a clear error before it exists."""
    path = out / name
    if not path.exists():
        raise FlowDPTError(f"{path} does not exist: run `{command}` without --stage report first")
    return json.loads(path.read_text())


def _cell(d: dict | None) -> str:
    return "–" if not d else f"{d['iqm']:.2f} [{d['low']:.2f}, {d['high']:.2f}]"


def write_report(out: str | Path) -> Path:
    """``ablation.md``, ``ablation_iqm.png`` and ``ablation_belief.png`` from ``ablation.json`` alone."""
    out = Path(out)
    res = read_result(out, "ablation.json", "flowdpt ablate head")
    c, heads = res["config"], res["heads"]
    lines = [f"# Action-head ablation on `{c['family']}`", "",
             f"Both heads trained by one command on the same data, config, {c['steps']} steps and seed {c['seed']} "
             f"(config: {c['config'] or 'the ablation default'}; the only difference is `model.head`). Evaluated "
             f"offline on the {len(c['held_out'])} held-out tasks, {c['eval_episodes']} episodes x "
             f"{c['eval_seeds']} seeds per task; normalised score (raw - random) / (demonstrator - random), IQM "
             f"over (task, seed) runs [95 % stratified-bootstrap CI].", ""]
    if all("offline" in heads.get(h, {}) for h in HEADS):
        _iqm_plot(res, out / "ablation_iqm.png")
        lines += ["| head | demonstrator prompt (k = %d) | empty context (k = 0) |" % c["context_len"],
                  "|---|---|---|"]
        lines += [f"| {h} | {_cell(heads[h]['offline']['own']['iqm'])} | {_cell(heads[h]['offline']['empty']['iqm'])} |"
                  for h in HEADS]
        a = res.get("acceptance")
        if a:
            lines += ["", f"Flow minus Gaussian, prompted: {a['difference']:+.2f} (acceptance: >= {a['margin']:+.2f}: "
                      f"**{'passed' if a['passed'] else 'not met'}**).", ""]
        lines += ["![IQM per head](ablation_iqm.png)", "", "Per held-out task, mean normalised score with the prompt:",
                  "", "| task | " + " | ".join(HEADS) + " |", "|---|" + "---|" * len(HEADS)]
        for t in c["held_out"]:
            lines.append(f"| {t} | " + " | ".join(f"{heads[h]['offline']['own']['per_task'].get(t, float('nan')):.2f}"
                                                  for h in HEADS) + " |")
        lines.append("")
    if all("belief" in heads.get(h, {}) for h in HEADS):
        _belief_plot(res, out / "ablation_belief.png")
        L = str(c["context_len"])
        lines += ["## Action samples at the decision state", "",
                  f"{heads['flow']['belief']['samples']} actions sampled at the start state of each held-out task, "
                  f"with no context and with a demonstrator prompt of {L} transitions. Shares of the samples "
                  "whose step hits the obstacle and that go round its left / right, mean over the tasks "
                  "(the demonstrator: 0 hit, about half each way).", "",
                  "| head | k | hit | left | right | entropy (nats) |", "|---|---|---|---|---|---|"]
        for h in HEADS:
            for k in ("0", L):
                rows = [t["queries"][0]["by_size"][k] for t in heads[h]["belief"]["tasks"].values()]
                if rows and "hit_share" in rows[0]:
                    m = {key: float(np.mean([r[key] for r in rows]))
                         for key in ("hit_share", "left_share", "right_share", "entropy")}
                    lines.append(f"| {h} | {k} | {m['hit_share']:.2f} | {m['left_share']:.2f} | "
                                 f"{m['right_share']:.2f} | {m['entropy']:.2f} |")
        lines += ["", "![belief at the decision state](ablation_belief.png)", ""]
    t = res.get("timings", {})
    if t:
        lines += ["Wall time: " + ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in t.items()) + ".", ""]
    md = out / "ablation.md"
    md.write_text("\n".join(lines))
    return md


def _iqm_plot(res: dict[str, Any], path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    heads = res["heads"]
    fig = Figure(figsize=(5.0, 3.4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    conds = (("own", f"prompt k={res['config']['context_len']}"), ("empty", "empty context"))
    w = 0.38
    for i, (cond, label) in enumerate(conds):
        xs = np.arange(len(HEADS)) + (i - 0.5) * w
        d = [heads[h]["offline"][cond]["iqm"] for h in HEADS]
        v = np.array([x["iqm"] for x in d])
        err = np.array([[x["iqm"] - x["low"] for x in d], [x["high"] - x["iqm"] for x in d]])
        ax.bar(xs, v, w, yerr=err, capsize=4, label=label, alpha=0.9 if cond == "own" else 0.45)
    ax.set_xticks(np.arange(len(HEADS)), [f"{h} head" for h in HEADS])
    ax.axhline(0, color="k", lw=0.6)
    ax.axhline(1, color="k", lw=0.6, ls=":")
    ax.set_ylabel("normalised score IQM (95% CI)")
    ax.set_title(f"{res['config']['family']}: held-out tasks, offline", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def _belief_plot(res: dict[str, Any], path: Path) -> None:
    """Rows: heads; columns: no context, full prompt. Samples of the first held-out task as dots on their KDE."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle
    from scipy.stats import gaussian_kde
    heads = res["heads"]
    name = next(iter(heads["flow"]["belief"]["tasks"]))
    sizes = [str(k) for k in heads["flow"]["belief"]["sizes"]]
    fig = Figure(figsize=(3.0 * len(sizes), 2.9 * len(HEADS)))
    FigureCanvasAgg(fig)
    params = heads["flow"]["belief"]["tasks"][name].get("params", {})
    for i, h in enumerate(HEADS):
        q = heads[h]["belief"]["tasks"][name]["queries"][0]
        for j, k in enumerate(sizes):
            ax = fig.add_subplot(len(HEADS), len(sizes), i * len(sizes) + j + 1)
            a = np.clip(np.asarray(q["by_size"][k]["actions"], np.float64), -1.5, 1.5)
            g = np.linspace(-1.5, 1.5, 80)
            gx, gy = np.meshgrid(g, g)
            if np.linalg.matrix_rank(np.cov(a.T)) == 2:
                z = gaussian_kde(a.T)(np.vstack([gx.ravel(), gy.ravel()])).reshape(gx.shape)
                ax.contourf(gx, gy, z, levels=12, cmap="viridis")
            ax.scatter(a[:, 0], a[:, 1], s=3, c="w", alpha=0.6)
            if "obstacle" in params:  # where the obstacle is, in action units, seen from the start
                o = (np.asarray(params["obstacle"]) - np.asarray(q["observation"])) / params["step_size"]
                ax.add_patch(Circle(tuple(o), params["obstacle_radius"] / params["step_size"], fill=False,
                                    color="r", lw=1.0))
            ax.set_xlim(-1.5, 1.5)
            ax.set_ylim(-1.5, 1.5)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            s = q["by_size"][k]
            hit = f", hit {s['hit_share']:.0%}" if "hit_share" in s else ""
            ax.set_title(f"{h} head, k = {k}{hit}", fontsize=8)
    fig.suptitle(f"{name}: actions sampled at the start state (red: the obstacle, in steps)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
