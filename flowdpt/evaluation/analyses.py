"""``flowdpt analyze``: the paper's analyses of a checkpoint (§5.3), each written to one report directory as
``<name>.json`` + PNGs, with ``report.md`` rebuilt from the JSON files alone:
- ``prompt-sweep``: offline IQM per family on held-out tasks, prompt sizes 0 and a log2 grid to the context length.
- ``online``: IQM per episode, per family and split; the training tasks' prompted scores beside their online ones.
- ``belief``: for fixed queries, action samples at growing context sizes, their 2-D KDE and entropy.
Rollouts run as evaluation jobs (``jobs.py``) under ``DIR/jobs``, so a killed analysis resumes."""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..data.format import write_json_atomic
from ..locks import exclusive
from ..errors import FlowDPTError
from .evaluate import _offline_runs
from .jobs import EvalJob, load_records, run_jobs
from .scores import IQMResult, aggregate, group_records

ANALYSES = ("prompt-sweep", "online", "belief")
BELIEF_SIZES = (0, 10, 100, 500)


def sweep_sizes(context_len: int) -> list[int]:
    """0 (no context), then 1, 2, 4, ... up to the context length (included even when not a power of 2)."""
    sizes = [0] + [2 ** i for i in range(int(math.log2(context_len)) + 1)]
    return sizes if sizes[-1] == context_len else sizes + [context_len]


def kde_entropy(samples: np.ndarray) -> float:
    """Differential entropy (nats) behind ``samples`` (n, d): -mean(log p_-i(x_i)) with scipy's Gaussian KDE
    (Scott's bandwidth). Leaving each sample's own kernel out removes the estimator's main bias at small n."""
    from scipy.stats import gaussian_kde
    x = np.asarray(samples, np.float64).reshape(len(samples), -1)
    n, d = x.shape
    if n < 3:
        raise ValueError(f"kde_entropy needs at least 3 samples, got {n}")
    kde = gaussian_kde(x.T)
    # the kernel's value at distance 0: N(0, covariance) at 0
    k0 = 1.0 / math.sqrt((2 * math.pi) ** d * np.linalg.det(np.atleast_2d(kde.covariance)))
    p_loo = (n * kde(x.T) - k0) / (n - 1)
    return float(-np.mean(np.log(np.maximum(p_loo, 1e-300))))


def _iqm_dict(records: list[dict], x: str) -> dict[str, dict]:
    return {str(k): v.to_dict() for k, v in aggregate(records, x=x).curve.items()}


def prompt_sweep(checkpoint: str | Path, tasks: Sequence[str], out: Path, *, context_len: int, episodes: int = 2,
                 seeds: int = 3, source: str = "demonstrator", data: str | None = None, workers: int = 1,
                 seed0: int = 0, plugins: tuple[str, ...] = ()) -> dict[str, Any]:
    sizes = sweep_sizes(context_len)
    jobs = [EvalJob(t, "offline", episodes, seeds, k, source, label="sweep") for t in tasks for k in sizes]
    with exclusive(out, "flowdpt analyze prompt-sweep"):
        run_jobs(checkpoint, jobs, out / "jobs", workers=workers, data=data, seed0=seed0, plugins=plugins)
    runs = _offline_runs(load_records(out / "jobs", jobs))
    fams = {fam: {"tasks": len({r["task"] for r in rs}), "curve": _iqm_dict(rs, "prompt_size")}
            for fam, rs in sorted(group_records(runs, "family").items())}
    return {"analysis": "prompt-sweep", "sizes": sizes, "source": source, "episodes": episodes, "seeds": seeds,
            "families": fams, "records": runs}


def online_curves(checkpoint: str | Path, train: Sequence[str], test: Sequence[str], out: Path, *,
                  context_len: int, episodes: int = 10, seeds: int = 3, source: str = "demonstrator",
                  data: str | None = None, workers: int = 1, seed0: int = 0, plugins: tuple[str, ...] = ()
                  ) -> dict[str, Any]:
    """Online curves on both splits, and the training tasks offline with a full prompt beside them."""
    train = [t for t in train if t not in set(test)]  # a task named in both is analysed once, as held out
    jobs = [EvalJob(t, "online", episodes, seeds, label="online") for t in list(train) + list(test)]
    jobs += [EvalJob(t, "offline", 2, seeds, context_len, source, label="own") for t in train]
    with exclusive(out, "flowdpt analyze online"):
        run_jobs(checkpoint, jobs, out / "jobs", workers=workers, data=data, seed0=seed0, plugins=plugins)
    recs = load_records(out / "jobs", jobs)
    online = [r for r in recs if r["mode"] == "online"]
    offline = _offline_runs([r for r in recs if r["mode"] == "offline"])
    curves, versus = {}, {}
    for fam, split in sorted({(r["family"], r["split"]) for r in online}):
        sel = [r for r in online if r["family"] == fam and r["split"] == split]
        curves[f"{fam} / {split}"] = _iqm_dict(sel, "episode")
        off = [r for r in offline if r["family"] == fam]
        if split == "train" and off:
            last = max(r["episode"] for r in sel)
            on = aggregate([r for r in sel if r["episode"] == last], x="episode").curve[last]
            pr = aggregate(off, x="prompt_size").curve[context_len]
            versus[fam] = {"online_last": on.to_dict(), "online_episode": last, "prompted": pr.to_dict(),
                           "relative": (pr.iqm - on.iqm) / abs(on.iqm) if on.iqm else None}
    return {"analysis": "online", "episodes": episodes, "seeds": seeds, "curves": curves,
            "prompted_vs_online": versus, "records": online + offline}


def belief(agent, tasks: Sequence[str], *, sizes: Sequence[int] = BELIEF_SIZES, samples: int = 100,
           queries: int = 4, source: str = "demonstrator", data: str | None = None, seed: int = 0) -> dict[str, Any]:
    """Action samples at growing context sizes (the first k transitions of a prompt) for fixed queries: evenly
    spaced observations of the agent's own first online episode. A query's samples share one seeded noise draw."""
    import torch
    from ..tasks import get_task
    from .prompts import make_prompt
    sizes = sorted({min(int(k), agent.context_len) for k in sizes})
    out: dict[str, Any] = {"analysis": "belief", "sizes": sizes, "samples": samples, "source": source, "tasks": {}}
    for name in tasks:
        task = get_task(name)
        env = task.make_env(seed)
        obs, _ = env.reset(seed=seed)
        agent.reset(name, num_envs=1, seeds=[seed])
        seen = []
        for _ in range(task.episode_length or 200):
            seen.append(np.asarray(obs, np.float32))
            obs, r, term, trunc, _ = env.step(agent.act(obs))
            agent.observe([r])
            if term or trunc:
                break
        env.close()
        picks = np.linspace(0, len(seen) - 1, queries).round().astype(int)
        prompt = make_prompt(source, name, max(sizes), data, seed) if max(sizes) else None
        g = torch.Generator().manual_seed(seed)
        empty = {"observations": np.zeros((0, task.obs_dim)), "actions": np.zeros((0, task.action_dim)),
                 "rewards": np.zeros(0)}
        per_query = []
        for qi in picks:
            noise = torch.randn(samples, task.action_dim, generator=g).numpy()
            row = {"step": int(qi), "observation": seen[qi].tolist(), "by_size": {}}
            for k in sizes:
                p = empty if k == 0 else {key: v[:k] for key, v in prompt.items()}
                agent.reset(name, prompt=p, num_envs=samples, seeds=list(range(samples)))
                acts = agent.act(np.repeat(seen[qi][None], samples, 0), noise=noise)
                row["by_size"][str(k)] = {"actions": acts.tolist(), "entropy": kde_entropy(acts)}
            per_query.append(row)
        ent = {str(k): float(np.mean([q["by_size"][str(k)]["entropy"] for q in per_query])) for k in sizes}
        out["tasks"][name] = {"family": task.domain, "queries": per_query, "entropy": ent}
    return out


def save(out: Path, result: dict[str, Any]) -> Path:
    path = out / f"{result['analysis']}.json"
    with exclusive(out, "flowdpt analyze"):
        write_json_atomic(path, result)
    return path


def _cell(d: dict | None) -> str:
    return "–" if not d else f"{d['iqm']:.2f} [{d['low']:.2f}, {d['high']:.2f}]"


def write_report(out: str | Path) -> Path:
    """report.md and the PNGs from whatever ``<analysis>.json`` files are in ``out``."""
    out = Path(out)
    with exclusive(out, "flowdpt analyze-report"):
        return _write_report(out)


def _write_report(out: Path) -> Path:
    from .plots import plot_offline, plot_online
    found = {a: json.loads((out / f"{a}.json").read_text()) for a in ANALYSES if (out / f"{a}.json").exists()}
    if not found:
        raise FlowDPTError(f"{out}: no analysis results ({', '.join(a + '.json' for a in ANALYSES)}) to report")
    lines = ["# Analyses", ""]
    if "prompt-sweep" in found:
        r = found["prompt-sweep"]
        curves = {fam: {int(k): IQMResult.from_dict(v) for k, v in f["curve"].items() if int(k) > 0}
                  for fam, f in r["families"].items()}
        plot_offline(curves, out / "prompt_sweep.png", title=f"Held-out tasks, offline, {r['source']} prompt")
        sizes = r["sizes"]
        lines += ["## Prompt-size sweep", "", f"Offline on held-out tasks, a {r['source']} prompt of k transitions "
                  f"(k = 0: no context), {r['episodes']} episodes x {r['seeds']} seeds per task; IQM [95 % CI]. "
                  f"Wall time {r.get('wall_s', 0):.0f} s.", "",
                  "| family | tasks | " + " | ".join(f"k={k}" for k in sizes) + " |", "|---|---|" + "---|" * len(sizes)]
        lines += [f"| {fam} | {f['tasks']} | " + " | ".join(_cell(f["curve"].get(str(k))) for k in sizes) + " |"
                  for fam, f in r["families"].items()]
        lines += ["", "![prompt sweep](prompt_sweep.png)", ""]
    if "online" in found:
        r = found["online"]
        curves = {k: {int(e): IQMResult.from_dict(v) for e, v in c.items()} for k, c in r["curves"].items()}
        plot_online(curves, out / "online_curves.png", title="Online from an empty context")
        lines += ["## Online curves", "", f"{r['episodes']} episodes x {r['seeds']} seeds per task, the context "
                  f"kept across episodes; IQM per episode [95 % CI]. Wall time {r.get('wall_s', 0):.0f} s.", "",
                  "| family / split | episode 1 | last |", "|---|---|---|"]
        for k, c in r["curves"].items():
            eps = sorted(c, key=int)
            lines.append(f"| {k} | {_cell(c[eps[0]])} | {_cell(c[eps[-1]])} (ep. {eps[-1]}) |")
        if r["prompted_vs_online"]:
            lines += ["", "Training tasks, prompted (offline, a full demonstrator prompt) against online (last "
                      "episode); the paper reports prompted +4.1 % over online.", "",
                      "| family | online last | prompted | prompted vs online |", "|---|---|---|---|"]
            for fam, v in r["prompted_vs_online"].items():
                rel = "–" if v["relative"] is None else f"{100 * v['relative']:+.1f} %"
                lines.append(f"| {fam} | {_cell(v['online_last'])} | {_cell(v['prompted'])} | {rel} |")
        lines += ["", "![online curves](online_curves.png)", ""]
    if "belief" in found:
        r = found["belief"]
        _belief_plots(r, out)
        sizes = r["sizes"]
        lines += ["## Action-belief contraction", "", f"{r['samples']} action samples per query, context = the "
                  f"first k transitions of a {r['source']} prompt; entropy in nats (leave-one-out Gaussian-KDE "
                  f"resubstitution, scipy), mean over the queries. Wall time {r.get('wall_s', 0):.0f} s.", "",
                  "| task | " + " | ".join(f"k={k}" for k in sizes) + " | falls at every step |",
                  "|---|" + "---|" * (len(sizes) + 1)]
        for name, t in r["tasks"].items():
            e = [t["entropy"][str(k)] for k in sizes]
            lines.append(f"| {name} | " + " | ".join(f"{v:.2f}" for v in e) + " | "
                         + ("yes" if all(b < a for a, b in zip(e, e[1:])) else "no") + " |")
        lines += ["", "![belief entropy](belief_entropy.png)", "", "![belief KDE](belief_kde.png)", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def _belief_plots(r: dict[str, Any], out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import gaussian_kde
    sizes = r["sizes"]
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for name, t in r["tasks"].items():
        ax.plot([max(k, 0.5) for k in sizes], [t["entropy"][str(k)] for k in sizes], marker="o", label=name)
    ax.set_xscale("log", base=2)
    ax.set_xlabel("context transitions (0 plotted at 0.5)")
    ax.set_ylabel("action entropy (nats)")
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "belief_entropy.png", dpi=120)
    plt.close(fig)
    qs = next(iter(r["tasks"].values()))["queries"]
    fig, axes = plt.subplots(len(qs), len(sizes), figsize=(2.2 * len(sizes), 2.0 * len(qs)), squeeze=False)
    for i, q in enumerate(qs):
        acts = {k: np.asarray(q["by_size"][str(k)]["actions"]) for k in sizes}
        pts = _project(np.concatenate(list(acts.values())))
        n = len(next(iter(acts.values())))
        lo, hi = pts.min(0), pts.max(0)
        for j, k in enumerate(sizes):
            p = pts[j * n:(j + 1) * n]
            ax = axes[i, j]
            if p.shape[1] == 1:
                xs = np.linspace(lo[0], hi[0], 200)
                ax.plot(xs, gaussian_kde(p[:, 0])(xs))
            else:
                gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 60), np.linspace(lo[1], hi[1], 60))
                z = gaussian_kde(p.T)(np.vstack([gx.ravel(), gy.ravel()])).reshape(gx.shape)
                ax.contourf(gx, gy, z, levels=12, cmap="viridis")
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(f"k = {k}", fontsize=8)
    fig.suptitle(f"{next(iter(r['tasks']))}: action belief per query (rows) and context size", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "belief_kde.png", dpi=110)
    plt.close(fig)


def _project(x: np.ndarray) -> np.ndarray:
    """Actions as they are up to 2-D; above, their first two TruncatedSVD components (scikit-learn)."""
    if x.shape[1] <= 2:
        return x
    try:
        from sklearn.decomposition import TruncatedSVD
    except ImportError:
        raise FlowDPTError("the belief plot of actions with more than 2 dimensions needs scikit-learn: "
                           "pip install 'flowdpt[analysis]'") from None
    return TruncatedSVD(n_components=2, random_state=0).fit_transform(x - x.mean(0))
