"""``flowdpt demo``: the whole pipeline on a CPU, with in-context RL measured. Collect CND histories of every
``point-goal`` and ``linear-lqr`` task, train the ``tiny`` FlowDPT on the training tasks, evaluate the held-out
tasks online from an empty context and offline with a demonstrator prompt, another task's prompt and no context
(both controls should score far below the right prompt); exit non-zero if a threshold is missed."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..atomic import atomic_write
from ..console import print_table
from ..evaluation.conditions import condition_jobs
from ..evaluation.evaluate import summarize
from ..evaluation.scores import aggregate, group_records, iqm_ci, iqm_episode_range, run_matrix, task_means
from ..tasks import select_tasks
from ..training import TrainConfig, train
from .stages import Runner, Stage, collect_families, evaluate, final_checkpoint, flat, stage_seconds

FAMILIES = ("point-goal", "linear-lqr")
THRESHOLDS = {"online_late": 0.8, "online_gain": 0.2, "offline": 0.7, "wrong_prompt_drop": 0.5,
              "context_gain_where_context_free_fails": 0.5}
# linear-lqr needs its context to act at all (B's direction decides the sign and axis of control): the query alone
# scores about random on its held-out systems, so the demo checks that the right prompt beats an empty context there.
NEEDS_CONTEXT = "linear-lqr"
CONDITIONS = {"online": "online", "own": "offline", "other": "offline_wrong_prompt", "empty": "offline_no_context"}


def run_demo(out: str | Path = "runs/demo", quick: bool = False, steps: int | None = None, seed: int = 0,
             layout: str = "paper") -> int:
    """Collect, train, evaluate and report (resumable); 1 when a threshold is missed (not with ``quick``)."""
    out = Path(out)
    episodes = 60 if quick else 200
    cfg = TrainConfig.from_yaml("demo")
    cfg.model.layout = layout
    cfg.data.distinct_queries = layout == "cached"  # what the cached layout's query copies allow
    cfg.steps = steps or (150 if quick else cfg.steps)
    cfg.data.root, cfg.out_dir, cfg.seed = str(out / "data"), str(out / "run"), seed
    cfg.save_every, cfg.log_every = max(cfg.steps // 5, 1), 50

    def collect_stage() -> None:
        rows = [r for r in collect_families(FAMILIES, out / "data", episodes, seed) if not r["skipped"]]
        for fam in FAMILIES:
            norm = {k: [(r[k] - r["random_score"]) / (r["demonstrator_score"] - r["random_score"])
                        for r in rows if r["task"].startswith(fam)] for k in ("first_tenth", "last_tenth")}
            if norm["first_tenth"]:
                print(f"      {fam}: {len(norm['first_tenth'])} tasks, normalised return first tenth "
                      f"{np.mean(norm['first_tenth']):.2f} -> last tenth {np.mean(norm['last_tenth']):.2f}")

    def evaluate_stage() -> None:
        tasks = [x.name for f in FAMILIES for x in select_tasks(f"{f}/*", split="test")]
        # online gets 4x the seeds: at 5 its episodes 8-10 check sat inside its CI (0.79 [0.75, 0.84]); 20 cost 100 s
        seeds, online_seeds, online_episodes = (2, 2, 4) if quick else (5, 20, 10)
        # another task's prompt: another held-out task of the family (the opposite goal, another system)
        jobs = condition_jobs(tasks, ("online", "own", "other"), prompt_size=cfg.model.context_len, episodes=3,
                              seeds=seeds, online_episodes=online_episodes, online_seeds=online_seeds,
                              prompt_source="demonstrator")
        jobs += condition_jobs(tasks, ("empty",), prompt_size=0, episodes=3, seeds=seeds)
        records = evaluate(final_checkpoint(cfg), jobs, out / "eval", seed0=seed, progress=False)
        by = {name: [r for r in records if r["condition"] == c] for c, name in CONDITIONS.items()}
        _write(out, {"quick": quick, "layout": layout, "records": by})

    data = {"families": FAMILIES, "episodes": episodes, "seed": seed}
    trained = {**data, **flat("train", cfg.to_dict())}
    Runner(out, [Stage("collect", collect_stage, data, say=f"{', '.join(FAMILIES)} ({episodes} episodes per "
                       f"history) -> {out / 'data'}"),
                 Stage("train", lambda: train(cfg, resume=True), trained, [final_checkpoint(cfg)],
                       say=f"the tiny model, {cfg.steps} steps on the training tasks"),
                 Stage("evaluate", evaluate_stage, {**trained, "quick": quick}, [out / "results.json"],
                       say="held-out tasks"),
                 Stage("report", lambda: report(out))]).run()
    if quick:
        print("--quick: a smoke run; thresholds are reported, not enforced")
        return 0
    return 0 if all(json.loads((out / "results.json").read_text())["checks"].values()) else 1


def _write(out: Path, res: dict) -> None:
    atomic_write(out / "results.json", json.dumps(res, indent=1, default=float))


def report(out: Path) -> None:
    """Print the table and the checks, and write results.json and the plots, from results.json's records."""
    saved = json.loads((out / "results.json").read_text())
    quick, layout = saved["quick"], saved["layout"]
    online, offline, wrong, empty = (saved["records"][name] for name in CONDITIONS.values())
    episodes = max(r["episode"] for r in online)
    held = {f: select_tasks(f"{f}/*", split="test") for f in FAMILIES}
    timings = {f"{k}_s": v for k, v in stage_seconds(out).items()}
    timings["total_s"] = sum(timings.values())
    pg_online = [r for r in online if r["family"] == "point-goal"]
    late = iqm_episode_range(pg_online, max(1, episodes - 2), episodes)
    first = iqm_episode_range(pg_online, 1, 1)
    table, checks, family_notes, curves = [], {}, [], {}
    for fam in FAMILIES:
        on = [r for r in online if r["family"] == fam]
        curve = curves[fam] = aggregate(on).curve
        off, wr = _per_run(offline, fam), _per_run(wrong, fam)
        own_t, free_t = _task_means(offline, fam), _task_means(empty, fam)
        fails = [t for t in free_t if free_t[t] <= 0.0]  # the query alone does no better than random
        gain = float(np.mean([own_t[t] - free_t[t] for t in fails])) if fails else float("nan")
        table.append({"family": fam, "tasks": len(held[fam]), "online_ep1": curve[1].iqm,
                      f"online_ep{episodes - 2}-{episodes}": iqm_episode_range(on, episodes - 2, episodes).iqm,
                      "offline_prompted": off.iqm, "offline_wrong_prompt": wr.iqm, "drop": off.iqm - wr.iqm,
                      "offline_no_context": _per_run(empty, fam).iqm, "context_free_fails": len(fails),
                      "gain_where_it_fails": gain})
        checks[f"{fam}: offline prompted IQM >= {THRESHOLDS['offline']}"] = off.iqm >= THRESHOLDS["offline"]
        checks[f"{fam}: wrong-task prompt drops the score by >= {THRESHOLDS['wrong_prompt_drop']}"] = \
            off.iqm - wr.iqm >= THRESHOLDS["wrong_prompt_drop"]
        if fam == NEEDS_CONTEXT:
            # reported, not enforced: a property of the family more than of the model (measured: 2-3 of 8 tasks)
            family_notes.append(f"{fam}: the query alone scores at or below random on {len(fails)} of "
                                f"{len(free_t)} held-out tasks (IQM {table[-1]['offline_no_context']:.2f})")
            key = "context_gain_where_context_free_fails"
            checks[f"{fam}: own prompt - empty context >= {THRESHOLDS[key]} where the query alone fails"] = \
                bool(fails) and gain >= THRESHOLDS[key]
    checks[f"point-goal online: IQM of episodes {episodes - 2}-{episodes} >= {THRESHOLDS['online_late']}"] = \
        late.iqm >= THRESHOLDS["online_late"]
    checks[f"point-goal online: episodes {episodes - 2}-{episodes} >= episode 1 + {THRESHOLDS['online_gain']}"] = \
        late.iqm >= first.iqm + THRESHOLDS["online_gain"]

    print()
    print_table(table, list(table[0]))
    print("\nnormalised IQM per online episode (held-out tasks, 95% stratified-bootstrap CI):")
    for fam, curve in curves.items():
        print(f"  {fam:10s} " + " ".join(f"{e}:{c.iqm:.2f}" for e, c in curve.items()))
    print(f"\npoint-goal online: episode 1 IQM {first.iqm:.3f} [{first.low:.3f}, {first.high:.3f}], episodes "
          f"{episodes - 2}-{episodes} IQM {late.iqm:.3f} [{late.low:.3f}, {late.high:.3f}]")
    print("timings: " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items()))
    for line in family_notes:
        print("  " + line)
    for k, v in checks.items():
        print(f"  [{'pass' if v else 'FAIL'}] {k}")

    res = {"thresholds": THRESHOLDS, "checks": checks, "table": table, "timings": timings, "quick": quick,
           "layout": layout, "family_notes": family_notes,
           "online": summarize(online, "online"), "offline": summarize(offline, "offline"),
           "offline_wrong_prompt": summarize(wrong, "offline"), "offline_no_context": summarize(empty, "offline"),
           "per_task": {t: {"own": v, "no_context": _task_means(empty, f).get(t)}
                        for f in FAMILIES for t, v in _task_means(offline, f).items()},
           "records": saved["records"]}
    _write(out, res)
    _plots(out, online, offline, wrong)
    print(f"results: {out / 'results.json'}; plots: {out / 'online.png'}, {out / 'offline.png'}")


def _task_means(records, fam) -> dict[str, float]:
    return task_means(r for r in records if r["family"] == fam)


def _per_run(records, fam):
    """IQM over (task, seed) runs of the offline episodes' mean score for one family."""
    return iqm_ci(run_matrix([r for r in records if r["family"] == fam]))


def _plots(out: Path, online, offline, wrong) -> None:
    from ..evaluation.plots import plot_offline, plot_online
    plot_online({f: aggregate(rs).curve for f, rs in group_records(online, "family").items()},
                out / "online.png", title="Held-out tasks, online from an empty context")
    curves = {f"{f}, {label}": {rs[0]["prompt_size"]: _per_run(rs, f)}
              for label, recs in (("own prompt", offline), ("other task's prompt", wrong))
              for f, rs in group_records(recs, "family").items()}
    plot_offline(curves, out / "offline.png", title="Held-out tasks, offline with a demonstrator prompt")
