"""The reproduction report: per suite and split, online and offline IQM with 95 % CIs, the context gain, the
paper's numbers and the figures; the model alone (the paper's agent), with REGENT's action mix in a column of its
own. Computed from ``results.json`` alone, so ``--stage report`` rebuilds it without rerunning."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .scores import IQMResult, aggregate, iqm_ci, run_matrix, task_means

# Vintix II on held-out tasks (the paper's appendix table "Vintix vs Vintix II", online / offline IQM)
PAPER_TEST = {"citylearn": (0.78, 0.78), "controlgym": (0.99, 1.00), "industrial_benchmark": (0.98, 0.96),
              "metaworld": (0.14, 0.69), "metadrive": (1.02, 1.02), "mujoco": (1.00, 1.00), "sinergym": (0.86, 0.92)}
# training tasks: the paper's single-vs-multi-domain table (multi-domain model, online / offline)
PAPER_TRAIN = {"industrial_benchmark": (0.99, 1.02), "metaworld": (0.85, 1.00), "sinergym": (1.00, 0.99)}
# Meta-World ML1 held-out goals, online (paper section 5)
PAPER_ML1_ONLINE = 0.85


def _iqm(records: Sequence[Mapping[str, Any]], seed: int = 0) -> IQMResult | None:
    return iqm_ci(run_matrix(records), seed=seed) if records else None


def context_gain_table(own: Sequence[Mapping[str, Any]],
                       records: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """Per task: own-prompt score, and for each control present (``other``: another task's prompt; ``empty``:
    no context) its score and the gain own - control."""
    mo = task_means(own)
    out: dict[str, dict[str, float]] = {t: {"own": v} for t, v in sorted(mo.items())}
    for c in ("other", "empty"):
        for t, v in task_means([r for r in records if r.get("condition") == c]).items():
            if t in out:
                out[t][c], out[t][f"gain_{c}"] = v, mo[t] - v
    return out


def _view(suite: str, domain: str, split: str) -> str:
    """The row a (suite, domain, split) lands in: Meta-World's ML1 goals are their own row."""
    if domain == "metaworld-ml1":
        return "test (ML1 goals)"
    if domain == "metaworld" and split == "test":
        return "test (ML45)"
    return split


def suite_mixes(res: Mapping[str, Any]) -> dict[str, float]:
    """Each suite's action mix as the results were made with it: its budget's ``retrieval_lambda``, else the
    run's (0: the model alone)."""
    run = float(res.get("retrieval_lambda") or 0.0)
    budgets = res.get("budgets") or {}
    suites = set(budgets) | {r["suite"] for r in res["records"]}
    own = {s: (budgets.get(s) or {}).get("retrieval_lambda") for s in suites}
    return {s: run if own[s] is None else float(own[s]) for s in sorted(suites)}


def model_alone_records(res: Mapping[str, Any]) -> tuple[list[dict], bool]:
    """The records as the report reads them (all the model alone but ``mix``), and whether ``res`` predates the
    model-alone jobs: then a mixed suite's own prompts become its ``mix`` cells, and its other prompts and (where
    the run mixed) the online episodes are left out, so those model-alone cells show as missing."""
    recs = list(res["records"])
    mixes = suite_mixes(res)
    if any(r.get("condition") == "mix" for r in recs) or not any(mixes.values()):
        return recs, False
    run = float(res.get("retrieval_lambda") or 0.0)
    out = []
    for r in recs:
        mixed = mixes.get(r["suite"], run) > 0
        if r.get("condition") == "own" and mixed:
            out.append({**r, "condition": "mix"})
        elif not ((r.get("condition") == "other" and mixed) or (r["mode"] == "online" and run > 0)):
            out.append(r)
    return out, True


def summarize_reproduction(res: Mapping[str, Any], seed: int = 0) -> dict[str, Any]:
    """Per (suite, split) row, the model alone's IQM + CI online (first/last episode) and offline (own prompt,
    other task's, empty context), the context gain per task, and the own prompt with the action mix
    (``offline_mix``, ``mix_lambda``) where the suite ran one. ``legacy``: see ``model_alone_records``."""
    recs, legacy = model_alone_records(res)
    mixes = suite_mixes(res)
    cells: dict[tuple[str, str], list[dict]] = {}
    for r in recs:
        cells.setdefault((r["suite"], _view(r["suite"], r["family"], r["split"])), []).append(r)
    rows = []
    for (suite, split), rs in sorted(cells.items()):
        online = [r for r in rs if r["mode"] == "online"]
        by = {c: [r for r in rs if r.get("condition") == c] for c in ("own", "other", "empty", "mix")}
        gains = context_gain_table(by["own"], rs)
        row: dict[str, Any] = {"suite": suite, "split": split, "tasks": len({r["task"] for r in rs})}
        if online:
            row["online_episodes"] = last = max(r["episode"] for r in online)
            row["online_first"] = _iqm([r for r in online if r["episode"] == 1], seed)
            row["online_last"] = _iqm([r for r in online if r["episode"] == last], seed)
        row["offline"] = _iqm(by["own"], seed)
        for key in ("other", "empty"):
            if by[key]:
                row[f"offline_{key}"] = _iqm(by[key], seed)
            per = {t: g[f"gain_{key}"] for t, g in gains.items() if f"gain_{key}" in g}
            if per:
                row[f"gain_{key}"] = float(np.mean(list(per.values())))
                row[f"gain_{key}_per_task"] = per
        if by["mix"]:
            row["offline_mix"], row["mix_lambda"] = _iqm(by["mix"], seed), mixes.get(suite)
        paper = PAPER_TEST.get(suite) if split.startswith("test") else PAPER_TRAIN.get(suite)
        if split == "test (ML1 goals)":
            paper = (PAPER_ML1_ONLINE, None)
        row["paper_online"], row["paper_offline"] = paper if paper else (None, None)
        rows.append(row)
    return {"rows": rows, "legacy": legacy, "per_task": task_means([r for r in recs if r.get("condition") == "own"])}


def _cell(x: IQMResult | None) -> str:
    return "–" if x is None else f"{x.iqm:.2f} [{x.low:.2f}, {x.high:.2f}]"


def _num(x: float | None) -> str:
    return "–" if x is None else f"{x:.2f}"


def _table(rows: list[dict[str, Any]]) -> str:
    """The headline table: the model alone, and the own prompt with the action mix where a suite ran one."""
    mixed = any("offline_mix" in r for r in rows)
    head = ("| suite | split | tasks | online ep. 1 | online last ep. | offline (own prompt) | offline (other task's "
            "prompt) | offline (empty context) | gain vs other | gain vs empty | "
            + ("own prompt + retrieval mix | " if mixed else "") + "paper online | paper offline |")
    lines = [head, "|" + "---|" * (12 + mixed)]
    for r in rows:
        last = f" (ep. {r['online_episodes']})" if "online_episodes" in r else ""
        lam = f" (λ {r['mix_lambda']:g})" if r.get("mix_lambda") is not None else ""
        lines.append(f"| {r['suite']} | {r['split']} | {r['tasks']} | {_cell(r.get('online_first'))} | "
                     f"{_cell(r.get('online_last'))}{last} | {_cell(r.get('offline'))} | "
                     f"{_cell(r.get('offline_other'))} | {_cell(r.get('offline_empty'))} | "
                     f"{_num(r.get('gain_other'))} | {_num(r.get('gain_empty'))} | "
                     + (f"{_cell(r.get('offline_mix'))}{lam} | " if mixed else "")
                     + f"{_num(r.get('paper_online'))} | {_num(r.get('paper_offline'))} |")
    return "\n".join(lines)


def _plots(records: Sequence[Mapping[str, Any]], rows: list[dict[str, Any]], out: Path) -> list[str]:
    from .plots import plot_online
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    made = []
    for split in ("train", "test"):
        online = [r for r in records if r["mode"] == "online" and r["split"] == split]
        curves = {suite: aggregate([r for r in online if r["suite"] == suite], x="episode").curve
                  for suite in sorted({r["suite"] for r in online})}
        if curves:
            name = f"online_{split}.png"
            plot_online(curves, out / name, title=f"{'Training' if split == 'train' else 'Held-out'} tasks, "
                                                 f"online from an empty context")
            made.append(name)
    for split_key in ("train", "test"):
        sel = [r for r in rows if r["split"].startswith(split_key) and r.get("offline") is not None]
        if not sel:
            continue
        fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(sel)), 3.6))
        x = np.arange(len(sel))
        labels = [r["suite"] + ("\n" + r["split"][len(split_key):].strip(" ()") if r["split"] != split_key else "")
                  for r in sel]
        bars = [("online ep. 1", "online_first"), ("online last", "online_last"), ("offline", "offline")]
        w = 0.8 / (len(bars) + 1)
        for k, (lab, key) in enumerate(bars):
            v = [r[key].iqm if r.get(key) is not None else np.nan for r in sel]
            lo = [r[key].iqm - r[key].low if r.get(key) is not None else 0 for r in sel]
            hi = [r[key].high - r[key].iqm if r.get(key) is not None else 0 for r in sel]
            ax.bar(x + (k - 1.5) * w, v, w, yerr=[lo, hi], label=lab, capsize=2)
        pv = [r.get("paper_offline") if r.get("paper_offline") is not None else np.nan for r in sel]
        ax.bar(x + 1.5 * w, pv, w, label="paper offline", color="0.75", hatch="//")
        ax.axhline(1.0, color="k", lw=0.6, ls="--")
        ax.set_xticks(x, labels, fontsize=8)
        ax.set_ylabel("normalised score (IQM, 95% CI)")
        ax.set_title(f"{'Training' if split_key == 'train' else 'Held-out'} tasks by domain")
        ax.legend(fontsize=7, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.18))
        fig.tight_layout()
        name = f"domains_{split_key}.png"
        fig.savefig(out / name, dpi=120)
        plt.close(fig)
        made.append(name)
    return made


def _curve_plot(curves: Mapping[str, Mapping[str, float]], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for suite, c in curves.items():
        ax.plot([max(int(k.split("-")[0]), 0.5) for k in c], list(c.values()), marker="o", ms=3, label=suite)
    ax.set_xscale("log", base=2)
    ax.axhline(1.0, color="k", lw=0.6, ls="--")
    ax.set_xlabel("context transitions seen (position; 0 plotted at 0.5)")
    ax.set_ylabel("training loss / query-only loss")
    ax.set_title("Does the model read its context? (end of training)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def suite_overrides(budgets: dict[str, dict[str, Any]], key: str) -> str:
    """"suite: value, ..." for the suites whose budget sets ``key`` (a prompt size > 0, a mix not None)."""
    return ", ".join(f"{s}: {v[key]:g}" for s, v in budgets.items()
                     if v.get(key) is not None and (key != "prompt_size" or v[key]))


def _mix_sentence(lam: float, per_suite: str, legacy: bool = False) -> str:
    """The report's line on REGENT's action mix: the recipe's lambda and the suites' own, and, for results
    from before the model-alone jobs, which cells that leaves empty."""
    if not lam and not per_suite:
        return ""
    return (" Every column but *own prompt + retrieval mix* is the model alone (the paper's agent). That column: "
            f"the own prompt, actions mixed with the nearest prompt state's, weight exp(−λ d / d_max), λ = {lam:g}"
            + (f" ({per_suite})" if per_suite else "") + "; a suite with λ = 0 runs no mix (`eval.retrieval_lambda`, "
            "`suites.<s>.retrieval_lambda`, REGENT's interpolation)."
            + (" These results predate the model-alone jobs: their prompted jobs ran with the mix, and their online "
               "ones too where λ > 0 (the mix reads the growing context), so those model-alone cells are empty "
               "(–) and the own prompts fill the mix column; rerun the evaluate stage to fill them."
               if legacy else ""))


def write_report(res: Mapping[str, Any], out: str | Path, timings: Mapping[str, Any] | None = None,
                 context_curves: Mapping[str, Mapping[str, float]] | None = None) -> Path:
    """report.md and its PNGs in ``out``. ``context_curves``: per suite, the training loss at each
    context-size bucket over the query-only loss (from the training log), drawn when given."""
    out = Path(out)
    summ = summarize_reproduction(res)
    rows = summ["rows"]
    figs = _plots(model_alone_records(res)[0], rows, out)
    if context_curves:
        _curve_plot(context_curves, out / "context_curve.png")
        figs.append("context_curve.png")
    b = res.get("budgets", {})
    own_size = suite_overrides(b, "prompt_size")
    lines = [f"# Reproduction report: recipe `{res['recipe']}`", "",
             "Normalised scores, (raw − random) / (demonstrator − random), with the random and demonstrator "
             "anchors measured at collection; IQM over (task, seed) runs with 95 % stratified-bootstrap CIs "
             f"(tasks are the strata). Offline: a fixed prompt of {res['prompt_size']} transitions"
             + (f" ({own_size})" if own_size else "") + ", "
             + ("rolled by the task's demonstrator (whole episodes, the last one cut)"
                if res.get("prompt_source") == "demonstrator" else
                "the end of the task's collected history (mostly the demonstrator's last episode)")
             + "; *other task's prompt*: the same from another task of the group; *empty context*: no context at "
             "all, the query alone. Context gain: own prompt − other task's prompt, and own prompt − empty context, "
             "mean over tasks. Online: the context starts empty and grows FIFO."
             + {"nearest": " Of a prompt longer than the context, the model sees at every step the transitions "
                           "nearest the observation (`eval.prompt_select: nearest`).",
                "auto": " Of a prompt longer than the context, the model sees at every step the transitions nearest "
                        "the observation for the groups trained on retrieved contexts (`data.nearest_domains`), its "
                        "last transitions elsewhere (`eval.prompt_select: auto`)."}.get(res.get("prompt_select"), "")
             + (_mix_sentence(res.get("retrieval_lambda") or 0.0, suite_overrides(b, "retrieval_lambda"),
                              summ["legacy"]) if any("offline_mix" in r for r in rows) else ""),
             "", _table(rows), ""]
    if timings and timings.get("stages"):
        st = timings["stages"]
        lines += ["## Wall time", "", "| stage | minutes |", "|---|---|"]
        lines += [f"| {k} | {v / 60:.1f} |" for k, v in st.items()]
        lines += [f"| **total** | **{sum(st.values()) / 60:.1f}** |", ""]
    if b:
        lines += ["## Evaluation budget per suite", "", "Tasks evaluated are per domain of the suite, evenly spaced "
                  "by name; 'all' means every task of the split.", "",
                  "| suite | seeds | online episodes | offline episodes | training tasks evaluated | held-out tasks "
                  "evaluated | held-out online |", "|---|---|---|---|---|---|---|"]
        lines += [f"| {s} | {v['eval_seeds']} | {v['online_episodes']} | {v['offline_episodes']} | "
                  f"{v['eval_train_tasks'] or 'all'} | {v.get('eval_test_tasks') or 'all'} | "
                  f"{'yes' if v.get('online_test', True) else 'no'} |" for s, v in b.items()]
        lines.append("")
    lines += ["## Figures", ""] + [f"![{f}]({f})" for f in figs] + [""]
    if context_curves:
        keys = list(next(iter(context_curves.values())))
        lines += ["## Training loss by context size (relative to the query-only loss)", "",
                  "Below 1: the model predicts the demonstrator's action better once it sees context. Flat at 1: "
                  "it acts from the query alone. Mean over the suite's groups, last 20 log rows of training.", "",
                  "| suite | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
        lines += [f"| {s} | " + " | ".join(f"{c.get(k, float('nan')):.2f}" for k in keys) + " |"
                  for s, c in context_curves.items()]
        lines.append("")
    gains = [r for r in rows if "gain_other_per_task" in r or "gain_empty_per_task" in r]
    if gains:
        lines += ["## Context gain per held-out task", "", "| suite | split | task | own − other | own − empty |",
                  "|---|---|---|---|---|"]
        for r in gains:
            go, ge = r.get("gain_other_per_task", {}), r.get("gain_empty_per_task", {})
            lines += [f"| {r['suite']} | {r['split']} | {t} | {_num(go.get(t))} | {_num(ge.get(t))} |"
                      for t in sorted(set(go) | set(ge))]
        lines.append("")
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
