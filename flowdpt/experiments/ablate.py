"""``flowdpt ablate head|ad``: an ablation as one command (docs/ABLATIONS.md). The arms are trained from one config,
step budget and seed on the same data and differ in one field; they are evaluated alike on the family's held-out
tasks (``DIR/eval/<arm>``) and reported from the ablation's JSON alone (``--stage report`` rebuilds it). Stages
(``stages.Runner``, resumable): collect (into ``DIR/data``), train (a run dir per arm), evaluate, report.

``head`` (``detour``, the multimodal family): the flow head against a diagonal Gaussian, offline with a full-context
demonstrator prompt and, as the control, an empty context; ``belief`` samples each head's actions at the start
state, where the demonstrator's action is bimodal. A command, not an ``analyze`` analysis: it trains two
checkpoints. Its default budget (``HEAD_DEFAULTS``, sized for a 2-core CPU) is what ``MARGIN`` was set against.

``ad`` (``point-goal``): DPT (``model.layout: paper``) against Algorithm Distillation (``ad``, Vintix I's model),
both with the flow head, online from an empty context and offline with a full-context demonstrator prompt (for AD a
prefix it appends its own transitions to). ``--data``: an existing dataset; ``--dpt``: the DPT arm is that
checkpoint and AD takes its training config."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ..data.format import write_json_atomic
from ..errors import FlowDPTError
from ..evaluation.conditions import condition_jobs
from ..evaluation.scores import aggregate, iqm_ci, iqm_episode_range, run_matrix, task_means
from ..inference import Agent
from ..tasks import get_task, select_tasks
from ..tasks.detour import segment_hits_disk
from ..training import TrainConfig, train
from ..training.checkpoint import read_checkpoint_info, resolve_checkpoint
from .stages import Runner, Stage, collect_families, evaluate, final_checkpoint, flat, stage_seconds

# The model when no --config is given: the tiny preset's optimiser, a 3-layer d=96 model.
MODEL = dict(n_layers=3, n_heads=4, d_model=96, d_ff=384, obs_emb=47, act_emb=47, rew_emb=2)
HEADS = ("flow", "gaussian")
# head: a context of three detour episodes
HEAD_DEFAULTS: dict[str, Any] = {"model": {**MODEL, "context_len": 48}, "steps": 4000, "batch_size": 32,
                                 "collect_episodes": 200, "eval_episodes": 3, "eval_seeds": 5, "belief_samples": 200}
MARGIN = 0.2  # the acceptance: flow IQM >= Gaussian IQM + MARGIN on the held-out tasks, offline prompted
ARMS = ("dpt", "ad")
LAYOUTS = {"dpt": "paper", "ad": "ad"}
LABELS = {"dpt": "DPT", "ad": "AD"}
# ad: a context of three point-goal episodes
AD_DEFAULTS: dict[str, Any] = {"model": {**MODEL, "context_len": 60}, "steps": 2000, "batch_size": 32,
                               "collect_episodes": 200, "eval_episodes": 10, "eval_seeds": 5, "offline_episodes": 3}
LATE = 3  # the headline online score: the mean of the last LATE episodes (8-10 of 10)


class _Ablation:
    """What both ablations share: the results JSON the stages fill in, the held-out tasks, the stages, the runner."""

    def __init__(self, out: Path, name: str, family: str, seed: int, progress: bool,
                 derive: Callable[[dict], None] | None = None):
        self.out, self.path, self.seed, self.progress, self.derive = out, out / name, seed, progress, derive
        self.res: dict[str, Any] = json.loads(self.path.read_text()) if self.path.exists() else {}
        self.held = [t.name for t in select_tasks(f"{family}/*", split="test")]
        if not self.held:
            raise FlowDPTError(f"family {family!r} has no held-out tasks to evaluate on")
        self.stages: list[Stage] = []

    def save(self) -> None:
        if self.derive:
            self.derive(self.res)
        self.out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.path, self.res)

    def collect(self, family: str, root: Path, episodes: int) -> dict[str, Any]:
        """The collect stage; returns what the data are made from (every later stage's inputs)."""
        data = {"family": family, "collect_episodes": episodes, "seed": self.seed}
        self.stages.append(Stage("collect", lambda: collect_families([family], root, episodes, self.seed,
                                                                     self.progress), data,
                                 say=f"{family}/* -> {root} ({episodes} episodes per history; complete tasks are "
                                     "skipped)"))
        return data

    def train(self, arm: str, cfg, data: dict[str, Any], entry: dict, what: str) -> Stage:
        """One arm's training, into ``cfg.out_dir``; its final checkpoint goes into ``entry``."""
        ck = final_checkpoint(cfg)
        def run() -> None:
            train(cfg, resume=True, progress=self.progress)
            entry["checkpoint"] = str(ck)
            self.save()
        self.stages.append(Stage(f"train {arm}", run, {**data, **flat("train", cfg.to_dict(), {"out_dir"})}, [ck],
                                 say=f"{what}, {cfg.steps} steps, seed {cfg.seed} -> {cfg.out_dir}"))
        return self.stages[-1]

    def evaluate(self, arm: str, checkpoint: str | Path, jobs: Sequence, inputs: dict[str, Any], entry: dict,
                 summary: Callable[[list[dict]], dict], say: str, workers: int) -> None:
        """One arm's evaluation jobs; ``summary(records)`` and the records go into ``entry``."""
        def run() -> None:
            if not Path(checkpoint).exists():
                raise FlowDPTError(f"no finished checkpoint {checkpoint}: run the train stage first")
            records = evaluate(checkpoint, jobs, self.out / "eval" / arm, workers=workers, seed0=self.seed,
                               progress=self.progress)
            entry.update(summary(records), records=records)
            self.save()
        self.stages.append(Stage(f"evaluate {arm}", run, inputs, [self.path], say=say))

    def run(self, kinds: Sequence[str] | None, report: Callable[[Path], Any]) -> dict[str, Any]:
        runner = Runner(self.out, self.stages + [Stage("report", lambda: report(self.out))])
        runner.plan(kinds)  # refuses a folder made with other settings before anything of it is overwritten
        self.save()
        runner.run()
        return self.res


def _arm_config(out: Path, arm: str, defaults: dict[str, Any], *, config: str | None, steps: int, seed: int):
    """An arm's config into ``out / arm``: ``config``, else the demo's with the ablation's model and batch size."""
    cfg = TrainConfig.from_yaml(config or "demo")
    if config is None:
        for k, v in defaults["model"].items():
            setattr(cfg.model, k, v)
        cfg.batch_size = defaults["batch_size"]
    cfg.steps, cfg.seed, cfg.out_dir = steps, seed, str(out / arm)
    cfg.save_every, cfg.log_every = max(steps // 4, 1), 50
    return cfg


def _read(path: Path, command: str) -> dict[str, Any]:
    """An ablation's saved JSON, which its report is rebuilt from; a clear error before it exists."""
    if not path.exists():
        raise FlowDPTError(f"{path} does not exist: run `{command}` without --stage report first")
    return json.loads(path.read_text())


def _cell(d: dict | None) -> str:
    return "–" if not d else f"{d['iqm']:.2f} [{d['low']:.2f}, {d['high']:.2f}]"


def _write_md(out: Path, name: str, lines: list[str]) -> Path:
    """The report ``out / name``: ``lines``, then the stages' wall time."""
    t = stage_seconds(out)
    wall = ["Wall time: " + ", ".join(f"{k} {v:.0f} s" for k, v in t.items()) + ".", ""] if t else []
    (out / name).write_text("\n".join(lines + wall))
    print(f"report: {out / name}")
    return out / name


# --------------------------------------------------------------------------------------------------- head
def head_config(head: str, out: Path, *, config: str | None, steps: int, seed: int):
    """The training config of one head: identical for both heads but for ``model.head`` and the run dir."""
    cfg = _arm_config(out, head, HEAD_DEFAULTS, config=config, steps=steps, seed=seed)
    cfg.model.head, cfg.data.root = head, str(out / "data")
    return cfg


def _head_summary(records: list[dict], seed: int) -> dict[str, Any]:
    by = {c: [r for r in records if r.get("condition") == c] for c in ("own", "empty")}
    return {"offline": {c: {"iqm": iqm_ci(run_matrix(rs), seed=seed).to_dict(), "per_task": task_means(rs)}
                        for c, rs in by.items()}}


def decision_state_stats(actions: np.ndarray, params: dict[str, Any], start: Sequence[float],
                         step_size: float) -> dict[str, float]:
    """Of actions sampled at the start state: the shares whose step hits the obstacle, goes round its left, right."""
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
    from ..evaluation.analyses import belief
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


def _acceptance(res: dict[str, Any]) -> None:
    """Flow minus Gaussian, prompted, against ``MARGIN``: once both heads are evaluated."""
    if all("offline" in res["heads"][h] for h in HEADS):
        f, g = (res["heads"][h]["offline"]["own"]["iqm"]["iqm"] for h in HEADS)
        res["acceptance"] = {"flow_iqm": f, "gaussian_iqm": g, "difference": f - g, "margin": MARGIN,
                             "passed": bool(f >= g + MARGIN)}


def run_head_ablation(family: str, out: str | Path, *, steps: int | None = None, seed: int = 0,
                      config: str | None = None, stages: Sequence[str] | None = None, workers: int = 1,
                      progress: bool = True, budget: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run the stages (default: all); ``ablation.json``'s content. ``budget``: overrides of ``HEAD_DEFAULTS``."""
    out = Path(out)
    if stages is not None and list(stages) == ["report"]:  # from the JSON alone, whatever the other flags say
        write_head_report(out)
        return _read(out / "ablation.json", "flowdpt ablate head")
    budget = {**HEAD_DEFAULTS, **(budget or {})}
    steps = int(steps or budget["steps"])
    cfgs = {h: head_config(h, out, config=config, steps=steps, seed=seed) for h in HEADS}
    L = cfgs["flow"].model.context_len
    episodes, seeds, samples = budget["eval_episodes"], budget["eval_seeds"], budget["belief_samples"]
    ab = _Ablation(out, "ablation.json", family, seed, progress, _acceptance)
    ab.res["config"] = {"family": family, "steps": steps, "seed": seed, "config": config, "held_out": ab.held,
                        "collect_episodes": budget["collect_episodes"], "eval_episodes": episodes,
                        "eval_seeds": seeds, "context_len": L, "prompt_source": "demonstrator", "margin": MARGIN,
                        "train": {h: c.to_dict() for h, c in cfgs.items()}}
    heads = ab.res.setdefault("heads", {h: {} for h in HEADS})
    data = ab.collect(family, out / "data", budget["collect_episodes"])
    trains = {h: ab.train(h, cfgs[h], data, heads[h], f"{h} head") for h in HEADS}
    jobs = condition_jobs(ab.held, ("own", "empty"), prompt_size=L, episodes=episodes, seeds=seeds,
                          prompt_source="demonstrator")
    for h in HEADS:
        ab.evaluate(h, trains[h].outputs[0], jobs, {**trains[h].inputs, "eval_episodes": episodes,
                                                    "eval_seeds": seeds}, heads[h], lambda r: _head_summary(r, seed),
                    f"{len(ab.held)} held-out tasks offline, demonstrator prompt of {L} and an empty context, "
                    f"{episodes} episodes x {seeds} seeds", workers)
    for h in HEADS:
        def belief(h: str = h) -> None:
            heads[h]["belief"] = _belief(str(trains[h].outputs[0]), ab.held, L, samples, seed)
            ab.save()
        ab.stages.append(Stage(f"belief {h}", belief, {**trains[h].inputs, "belief_samples": samples}, [ab.path],
                               say=f"{samples} action samples at the start state of each held-out task"))
    return ab.run(stages, write_head_report)


def write_head_report(out: str | Path) -> Path:
    """``ablation.md``, ``ablation_iqm.png`` and ``ablation_belief.png`` from ``ablation.json`` alone."""
    from ..evaluation.plots import plot_online
    out = Path(out)
    res = _read(out / "ablation.json", "flowdpt ablate head")
    c, heads, a = res["config"], res["heads"], res.get("acceptance")
    lines = [f"# Action-head ablation on `{c['family']}`", "",
             f"Both heads trained by one command on the same data, config, {c['steps']} steps and seed {c['seed']} "
             f"(config: {c['config'] or 'the ablation default'}; the only difference is `model.head`). Evaluated "
             f"offline on the {len(c['held_out'])} held-out tasks, {c['eval_episodes']} episodes x "
             f"{c['eval_seeds']} seeds per task; normalised score (raw - random) / (demonstrator - random), IQM "
             f"over (task, seed) runs [95 % stratified-bootstrap CI].", ""]
    if all("offline" in heads.get(h, {}) for h in HEADS):
        offline = {h: heads[h]["offline"] for h in HEADS}
        curves = {f"{h} head": {0: o["empty"]["iqm"], c["context_len"]: o["own"]["iqm"]} for h, o in offline.items()}
        plot_online(curves, out / "ablation_iqm.png", title=f"{c['family']}: held-out tasks, offline",
                    xlabel="context size k (a demonstrator prompt; 0: empty)")
        lines += ["| head | demonstrator prompt (k = %d) | empty context (k = 0) |" % c["context_len"], "|---|---|---|"]
        lines += [f"| {h} | {_cell(o['own']['iqm'])} | {_cell(o['empty']['iqm'])} |" for h, o in offline.items()]
        if a:
            lines += ["", f"Flow minus Gaussian, prompted: {a['difference']:+.2f} (acceptance: >= {a['margin']:+.2f}: "
                      f"**{'passed' if a['passed'] else 'not met'}**).", ""]
        lines += ["![IQM per head](ablation_iqm.png)", "", "Per held-out task, mean normalised score with the prompt:",
                  "", "| task | " + " | ".join(HEADS) + " |", "|---|" + "---|" * len(HEADS)]
        for t in c["held_out"]:
            lines.append(f"| {t} | " + " | ".join(f"{o['own']['per_task'].get(t, float('nan')):.2f}"
                                                  for o in offline.values()) + " |")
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
                    m = [np.mean([r[x] for r in rows]) for x in ("hit_share", "left_share", "right_share", "entropy")]
                    lines.append(f"| {h} | {k} | " + " | ".join(f"{v:.2f}" for v in m) + " |")
        lines += ["", "![belief at the decision state](ablation_belief.png)", ""]
    if a:
        print(f"prompted IQM: flow {a['flow_iqm']:.3f}, gaussian {a['gaussian_iqm']:.3f}, difference "
              f"{a['difference']:+.3f} (margin {a['margin']:+.2f}: {'passed' if a['passed'] else 'not met'})")
    return _write_md(out, "ablation.md", lines)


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
            ax.set(xlim=(-1.5, 1.5), ylim=(-1.5, 1.5), aspect="equal", xticks=[], yticks=[])
            s = q["by_size"][k]
            hit = f", hit {s['hit_share']:.0%}" if "hit_share" in s else ""
            ax.set_title(f"{h} head, k = {k}{hit}", fontsize=8)
    fig.suptitle(f"{name}: actions sampled at the start state (red: the obstacle, in steps)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


# ----------------------------------------------------------------------------------------------------- ad
def ad_arm_config(arm: str, out: Path, *, family: str, data: Path, config: str | None, steps: int | None, seed: int,
                  base: dict[str, Any] | None = None):
    """One arm's config, differing only in ``model.layout`` and run dir; ``base``: a DPT config to copy (--dpt)."""
    if base is None:
        cfg = _arm_config(out, arm, AD_DEFAULTS, config=config, steps=steps or AD_DEFAULTS["steps"], seed=seed)
        cfg.data.tasks, cfg.data.root = f"{family}/*", str(data)
    else:
        cfg = TrainConfig.from_dict(base)
        cfg.model.groups = {}
        cfg.data.distinct_queries, cfg.data.independent_query = False, 0.0  # DPT query options
        cfg.steps, cfg.out_dir = steps or cfg.steps, str(out / arm)
        cfg.save_every, cfg.log_every = max(cfg.steps // 4, 1), 50
    cfg.model.layout = LAYOUTS[arm]
    return cfg


def _ad_summary(records: list[dict], seed: int) -> dict[str, Any]:
    """Online: the IQM curve per episode, the first and the last LATE episodes; offline: the prompted IQM."""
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
    """Run the stages (default: all); ``ad.json``'s content. ``budget``: overrides of ``AD_DEFAULTS``."""
    out = Path(out)
    if stages is not None and list(stages) == ["report"]:  # from the JSON alone, whatever the other flags say
        write_ad_report(out)
        return _read(out / "ad.json", "flowdpt ablate ad")
    budget = {**AD_DEFAULTS, **(budget or {})}
    base = None
    if dpt:
        dpt = str(resolve_checkpoint(dpt))
        base = {k: v for k, v in read_checkpoint_info(dpt)[0].items() if k not in ("model_type", "checksums")}
        if (base.get("model") or {}).get("layout") == "ad":
            raise FlowDPTError(f"--dpt {dpt}: that is an AD checkpoint (model.layout: ad); give a DPT one")
        if config:
            raise FlowDPTError("--dpt and --config exclude each other: with --dpt, AD takes the DPT checkpoint's "
                               "training config")
    cfgs = {a: ad_arm_config(a, out, family=family, data=Path(data) if data else out / "data", config=config,
                             steps=steps, seed=seed, base=base) for a in ARMS}
    root, L = Path(cfgs["ad"].data.root), cfgs["ad"].model.context_len
    ab = _Ablation(out, "ad.json", family, seed, progress)
    ab.res["config"] = {"family": family, "steps": cfgs["ad"].steps, "seed": cfgs["ad"].seed, "config": config,
                        "dpt": dpt, "data": str(root), "held_out": ab.held, "context_len": L,
                        "budget": {k: v for k, v in budget.items() if k != "model"},
                        "train": {a: c.to_dict() for a, c in cfgs.items()}}
    if base is not None:
        ab.res["config"]["train"]["dpt"] = base
    arms = ab.res.setdefault("arms", {a: {} for a in ARMS})
    source = {"data": str(root)} if data or base else ab.collect(family, root, budget["collect_episodes"])
    checkpoints, inputs = {}, {}
    for a in ARMS:
        if a == "dpt" and dpt:
            arms[a]["checkpoint"] = checkpoints[a] = dpt
            inputs[a] = {**source, "dpt": dpt}
        else:
            st = ab.train(a, cfgs[a], source, arms[a], f"{LABELS[a]} (layout {LAYOUTS[a]})")
            checkpoints[a], inputs[a] = st.outputs[0], st.inputs
    jobs = condition_jobs(ab.held, ("online", "own"), prompt_size=L, episodes=budget["offline_episodes"],
                          seeds=budget["eval_seeds"], online_episodes=budget["eval_episodes"],
                          prompt_source="demonstrator")
    evaluation = {k: budget[k] for k in ("eval_episodes", "eval_seeds", "offline_episodes")}
    for a in ARMS:
        ab.evaluate(a, checkpoints[a], jobs, {**inputs[a], **evaluation}, arms[a], lambda r: _ad_summary(r, seed),
                    f"{LABELS[a]}: {len(ab.held)} held-out tasks online ({budget['eval_episodes']} episodes) and "
                    f"offline (demonstrator prompt of {L}), {budget['eval_seeds']} seeds", workers)
    return ab.run(stages, write_ad_report)


def _budget(t: dict[str, Any]) -> str:
    m = t["model"]
    return (f"{m['n_layers']} layers, d={m['d_model']}, context {m['context_len']}, {m['head']} head, "
            f"{t['steps']} steps x batch {t['batch_size']}, lr {t['optim']['lr']:g}, seed {t['seed']}")


def write_ad_report(out: str | Path) -> Path:
    """``ad.md`` and ``ad_online.png`` from ``ad.json`` alone."""
    from ..evaluation.plots import plot_online
    out = Path(out)
    res = _read(out / "ad.json", "flowdpt ablate ad")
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
            on, off = arms[a]["online"], arms[a]["offline"]["iqm"]
            lines.append(f"| {LABELS[a]} | {_cell(on['curve'].get('1'))} | {_cell(on['late'])} | {_cell(on['all'])} "
                         f"| {_cell(off)} |")
            print(f"{LABELS[a]}: online IQM episodes {lo}-{hi} {on['late']['iqm']:.3f} [{on['late']['low']:.3f}, "
                  f"{on['late']['high']:.3f}], offline prompted {off['iqm']:.3f} [{off['low']:.3f}, {off['high']:.3f}]")
        lines += ["", "![online IQM per episode](ad_online.png)", "",
                  "Per held-out task, mean normalised score online (all episodes) / offline:", "",
                  "| task | " + " | ".join(LABELS[a] for a in ARMS) + " |", "|---|" + "---|" * len(ARMS)]
        for t in c["held_out"]:
            lines.append(f"| {t} | " + " | ".join(
                f"{arms[a]['online']['per_task'].get(t, float('nan')):.2f} / "
                f"{arms[a]['offline']['per_task'].get(t, float('nan')):.2f}" for a in ARMS) + " |")
        lines.append("")
    return _write_md(out, "ad.md", lines)
