"""``flowdpt reproduce``: collect -> train -> evaluate -> report for one recipe, resumable stage by stage; the report
is rebuilt from results.json alone; a suite whose package is missing is skipped. A rerun with another recipe
compares each stage's inputs with those recorded: changed data settings are refused (collecting again would
discard histories), a changed training starts afresh, a changed evaluation drops results.json and reruns."""
from __future__ import annotations

import copy
import dataclasses
import importlib.util
import json
import os
import time
import warnings
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..collection import CollectConfig, collect
from ..data.format import write_json_atomic
from ..errors import FlowDPTError, UnknownTaskError
from ..evaluation.conditions import condition_jobs
from ..evaluation.jobs import EvalJob, load_records, run_jobs
from ..locks import exclusive
from ..shards import parse_shard
from ..tasks import Task, select_tasks
from ..training.checkpoint import claim_run_dir, resolve_checkpoint
from .recipe import Recipe, SuiteBudget
from .stages import RECORD, Runner, Stage, differences, flat

STAGES = ("collect", "train", "evaluate", "report")
# the Python package each suite needs (None: flowdpt ships what it needs)
SUITE_PACKAGES = {"mujoco": "mujoco", "metaworld": "metaworld", "controlgym": "controlgym",
                  "industrial_benchmark": None, "citylearn": "citylearn", "metadrive": "metadrive",
                  "sinergym": "sinergym", "kinetix": "kinetix", "point-goal": None, "linear-lqr": None}


def suite_tasks(suite: str, budget: SuiteBudget, split: str) -> list[Task]:
    """The suite's runnable tasks of one split (tasks no install can run, e.g. Pusher-v4, left out)."""
    return [t for t in select_tasks(budget.patterns(suite), split=split) if not t.params.get("unavailable")]


def missing_package(suite: str, budget: SuiteBudget) -> str | None:
    """The missing package that keeps ``suite`` from running here, or None. A suite not in ``SUITE_PACKAGES``
    needs the package of its name, unless runnable tasks are registered for it (a plugin family's)."""
    pkg = SUITE_PACKAGES.get(suite, suite)
    if suite not in SUITE_PACKAGES:
        try:
            if any(t.runnable for t in select_tasks(budget.patterns(suite))):
                pkg = None
        except UnknownTaskError:  # no task of that name: the suite's package has not registered it
            pass
    if pkg and importlib.util.find_spec(pkg) is None:
        return pkg
    if not suite_tasks(suite, budget, "train") + suite_tasks(suite, budget, "test"):
        return f"(no task matches {budget.patterns(suite)!r})"
    return None


def evenly_spaced(tasks: Sequence[Task], k: int) -> list[Task]:
    """Up to ``k`` tasks of each domain (so Meta-World keeps ML45 and ML1), spread by name; all for k <= 0."""
    out = []
    for dom in sorted({t.domain for t in tasks}):
        ts = sorted((t for t in tasks if t.domain == dom), key=lambda t: t.name)
        if 0 < k < len(ts):
            ts = [ts[i] for i in np.unique(np.round(np.linspace(0, len(ts) - 1, k)).astype(int))]
        out += ts
    return out


def suite_mix(recipe: Recipe, suite: str) -> float:
    """The action mix of ``suite``'s prompted jobs: its own ``retrieval_lambda``, else the recipe's."""
    lam = recipe.suites[suite].retrieval_lambda
    return recipe.eval.retrieval_lambda if lam is None else lam


def eval_jobs(recipe: Recipe, suites: Sequence[str], prompt_size: int) -> list[EvalJob]:
    """The recipe's evaluation: training tasks online + offline, held-out tasks offline (own prompt; for the
    context gain another task's and an empty one) and online. Every job is the model alone, plus the own-prompt
    jobs with the mix (``mix``) where ``suite_mix`` > 0; model-alone jobs carry λ 0 where a λ is set (the run's
    agent acts with the recipe's, and online the mix would read the growing context), else None."""
    jobs: list[EvalJob] = []
    gain = ("other", "empty") if recipe.eval.context_gain else ()
    for s in suites:
        b = recipe.suites[s]
        train, test = suite_tasks(s, b, "train"), suite_tasks(s, b, "test")
        lam = suite_mix(recipe, s)
        mix = ("mix",) if lam > 0 else ()
        alone = 0.0 if recipe.eval.retrieval_lambda > 0 or b.retrieval_lambda is not None else None
        common = dict(prompt_size=b.prompt_size or prompt_size, episodes=b.offline_episodes, seeds=b.eval_seeds,
                      online_episodes=b.online_episodes, prompt_source=recipe.eval.prompt_source,
                      pool=train + test, retrieval_lambda=alone, mix_lambda=lam if mix else None)
        jobs += condition_jobs(evenly_spaced(train, b.eval_train_tasks), ("online", "own") + mix, **common)
        jobs += condition_jobs(evenly_spaced(test, b.eval_test_tasks),
                               (("online",) if b.online_test else ()) + ("own",) + mix + gain, **common)
    return jobs


# ------------------------------------------------------------------------------------- what a rerun redoes
# The recipe's fields each stage's outputs are made from (each stage's include the previous stage's); fields that
# change no number (worker counts, logging, measured costs, the recipe's name) are left out.
DATA_FIELDS = ("tasks", "train_episodes", "test_episodes", "score_episodes")
EVAL_FIELDS = ("eval_seeds", "online_episodes", "offline_episodes", "eval_train_tasks", "eval_test_tasks",
               "online_test", "prompt_size", "retrieval_lambda")
# training fields that change no weight (or are set from --out and the suites)
TRAIN_IGNORED = {"out_dir", "data.root", "data.tasks", "threads", "tensorboard", "keep_checkpoints", "log_every",
                 "save_every"}


def stage_inputs(recipe: Recipe, suites: Sequence[str]) -> dict[str, dict[str, Any]]:
    """{stage: {recipe field: value}} for ``suites``, each stage's including the previous one's (new data: new run)."""
    collect: dict[str, Any] = {"collect.seed": recipe.collect.seed}
    evaluate: dict[str, Any] = {}
    for s in suites:
        b = recipe.suites[s]
        collect.update({f"suites.{s}.{k}": getattr(b, k) for k in DATA_FIELDS})
        evaluate.update({f"suites.{s}.{k}": getattr(b, k) for k in EVAL_FIELDS})
    train = {**collect, **flat("train", recipe.train.to_dict(), TRAIN_IGNORED)}
    evaluate.update(flat("eval", {k: v for k, v in dataclasses.asdict(recipe.eval).items() if k != "workers"}))
    return {"collect": collect, "train": train, "evaluate": {**train, **evaluate}}


def legacy_record(out: Path) -> dict[str, dict[str, Any]] | None:
    """The record of a folder from before ``stages.json`` (recipe.json only): every stage made from it."""
    path = out / "recipe.json"
    if (out / RECORD).exists() or not path.exists():
        return None
    try:
        old = Recipe.from_dict(json.loads(path.read_text()))
    except (ValueError, TypeError, FlowDPTError) as e:
        raise FlowDPTError(f"{path}: cannot be read as the record of this folder's recipe ({e}); expected the file "
                           f"flowdpt reproduce wrote, or use another --out") from None
    return stage_inputs(old, [s for s, b in old.suites.items() if missing_package(s, b) is None])


def refuse_data_changes(out: Path, recorded: dict[str, Any] | None, current: dict[str, dict]) -> None:
    """Refuses a change to collected data: a budget of a suite in both recipes, or the seed (one line)."""
    if not recorded or "collect" not in recorded:
        return
    old, new = recorded["collect"], current["collect"]
    shared = [k for k in set(old) | set(new) if not k.startswith("suites.") or (k in old and k in new)]
    bad = differences({k: old[k] for k in shared if k in old}, {k: new[k] for k in shared if k in new})
    if bad:
        raise FlowDPTError(f"{out}: the recipe's data settings differ from those {out / 'data'} was collected with "
                           f"({'; '.join(bad)}); collecting again would discard histories, so use another --out "
                           f"(or restore the recipe, or remove {out / 'data'})")


# ---------------------------------------------------------------------------------------------- stages
class Reproduction:
    def __init__(self, recipe: Recipe, out: str | Path, *, plugins: tuple[str, ...] = (), progress: bool = True):
        self.recipe, self.out, self.plugins, self.progress = recipe, Path(out), plugins, progress
        self.data, self.run_dir, self.eval_dir = self.out / "data", self.out / "train", self.out / "eval"
        self.suites: list[str] = []
        for s, b in recipe.suites.items():
            why = missing_package(s, b)
            if why:
                print(f"skipping suite {s}: {why} is not installed (see docs/domains/README.md)")
            else:
                self.suites.append(s)
        if not self.suites:
            raise FlowDPTError(f"recipe {recipe.name!r}: none of its suites ({', '.join(recipe.suites)}) can run here")

    @property
    def prompt_size(self) -> int:
        return self.recipe.eval.prompt_size or int(self.recipe.train.model.context_len)

    def collect(self) -> None:
        r = self.recipe
        for s in self.suites:
            b = r.suites[s]
            for split, episodes in (("train", b.train_episodes), ("test", b.test_episodes)):
                names = [t.name for t in suite_tasks(s, b, split)]
                if not names or episodes < 1:
                    continue
                cfg = CollectConfig(episodes=episodes, score_episodes=b.score_episodes, workers=r.collect.workers,
                                    seed=r.collect.seed)
                t0 = time.perf_counter()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", UserWarning)
                    rows = collect(",".join(names), self.data, cfg, plugins=self.plugins, progress=self.progress)
                new = [x for x in rows if not x["skipped"]]
                print(f"  collect {s} {split}: {len(names)} tasks ({len(new)} new, "
                      f"{sum(x['transitions'] for x in new):,} new transitions) in {time.perf_counter() - t0:.0f} s",
                      flush=True)

    def runner(self, workers: int | None = None, shard: str | None = None) -> Runner:
        """The four stages under their change rules (the module docstring); a refusal comes before anything runs."""
        inputs, results = stage_inputs(self.recipe, self.suites), self.out / "results.json"
        final = self.run_dir / "checkpoints" / f"step-{self.recipe.train.steps:07d}"
        say = f"recipe {self.recipe.name!r} -> {self.out}"
        runner = Runner(self.out, [
            Stage("collect", self.collect, inputs["collect"], redo=lambda: None, say=say),  # new suites beside
            Stage("train", self.train, inputs["train"], [final], redo=self.drop_run, redone="from scratch", say=say),
            Stage("evaluate", lambda: self.evaluate(workers, shard) is not None, inputs["evaluate"], [results],
                  redo=lambda: results.unlink(missing_ok=True), say=say),
            Stage("report", self.report, say=say)], noun="recipe", record=legacy_record(self.out))
        refuse_data_changes(self.out, runner.recorded, runner.current)
        return runner

    def drop_run(self) -> None:
        """A resumed old run would mix two recipes' steps: replace it, as train's --fresh does."""
        with exclusive(self.run_dir, "flowdpt reproduce train"):
            claim_run_dir(self.run_dir, resume=False, fresh=True)

    def train(self) -> None:
        from ..training import train
        cfg = copy.deepcopy(self.recipe.train)
        cfg.data.root, cfg.out_dir = str(self.data), str(self.run_dir)
        cfg.data.tasks = ",".join(p for s in self.suites for p in self.recipe.suites[s].patterns(s).split(","))
        train(cfg, resume=True, progress=self.progress)

    def jobs(self) -> list[EvalJob]:
        return eval_jobs(self.recipe, self.suites, self.prompt_size)

    def evaluate(self, workers: int | None = None, shard: str | None = None) -> dict[str, Any] | None:
        ck = resolve_checkpoint(self.run_dir)
        jobs = self.jobs()
        e = self.recipe.eval
        # shards of one evaluation run side by side in one folder: each locks its own slice, a whole run the folder
        kn = parse_shard(shard)
        lock_dir = self.eval_dir / f".shard-{kn[0]}-of-{kn[1]}" if kn else self.eval_dir
        with exclusive(lock_dir, f"flowdpt reproduce evaluate{f' --shard {shard}' if shard else ''}"):
            res = run_jobs(ck, jobs, self.eval_dir, workers=workers or e.workers, data=self.data, device=e.device,
                           seed0=e.seed, plugins=self.plugins, progress=self.progress, batch_tasks=e.batch_tasks,
                           shard=shard, retrieval_lambda=e.retrieval_lambda, prompt_select=e.prompt_select)
            print(f"  evaluate: {res['done']} job(s) run, {res['skipped']} already done ({len(jobs)} in the recipe)")
            if not shard:
                return self.write_results(load_records(self.eval_dir, jobs))
        print(f"  shard {shard}: merge with `flowdpt reproduce --recipe ... --out {self.out} --stage evaluate` "
              f"once every shard's eval/jobs/*.json is in {self.eval_dir / 'jobs'}")
        return None

    def write_results(self, records: list[dict]) -> dict[str, Any]:
        suite_of = {t.name: s for s in self.suites for sp in ("train", "test")
                    for t in suite_tasks(s, self.recipe.suites[s], sp)}
        for r in records:
            r["suite"] = suite_of.get(r["task"], r["family"])
        res = {"recipe": self.recipe.name, "suites": self.suites, "prompt_size": self.prompt_size,
               "retrieval_lambda": self.recipe.eval.retrieval_lambda,
               "prompt_source": self.recipe.eval.prompt_source, "prompt_select": self.recipe.eval.prompt_select,
               "budgets": {s: vars(self.recipe.suites[s]) for s in self.suites}, "records": records}
        write_json_atomic(self.out / "results.json", res)
        return res

    def report(self) -> Path:
        from ..evaluation.report import write_report
        path = self.out / "results.json"
        if not path.exists():
            raise FlowDPTError(f"{path} does not exist: run the evaluate stage first")
        timings = json.loads((self.out / "timings.json").read_text()) if (self.out / "timings.json").exists() else {}
        return write_report(json.loads(path.read_text()), self.out, timings=timings,
                            context_curves=self.context_curves())

    def context_curves(self, last_rows: int = 20) -> dict[str, dict[str, float]]:
        """Per suite, the training loss per context bucket over the query-only loss (last ``last_rows`` logs)."""
        path = self.run_dir / "metrics.jsonl"
        if not path.exists():
            return {}
        rows = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
        rows = [r["context_curve"] for r in rows if r.get("context_curve")][-last_rows:]
        suite_of_group = {t.group: s for s in self.suites for t in suite_tasks(s, self.recipe.suites[s], "train")}
        acc: dict[str, dict[str, list[float]]] = {}
        for row in rows:
            for g, curve in row.items():
                s = suite_of_group.get(g)
                if s is None or not curve.get("0"):
                    continue
                for k, v in curve.items():
                    acc.setdefault(s, {}).setdefault(k, []).append(v / curve["0"])
        return {s: {k: float(np.mean(v)) for k, v in c.items()} for s, c in sorted(acc.items())}


def run(recipe: Recipe, out: str | Path, stages: Sequence[str] | None = None, *, workers: int | None = None,
        shard: str | None = None, plugins: tuple[str, ...] = (), progress: bool = True) -> int:
    rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and list(stages or ()) != ["train"]:
        raise FlowDPTError(f"under torchrun (WORLD_SIZE={world}) run the train stage alone (--stage train); "
                           f"collect, evaluate and report run as plain processes (they shard with --shard K/N)")
    rep = Reproduction(recipe, out, plugins=plugins, progress=progress and rank == 0)
    runner = rep.runner(workers, shard)
    stale = runner.plan(stages)
    if "train" in stale and world > 1:  # every rank would have to agree on dropping the run first
        raise FlowDPTError(f"{rep.run_dir}: the recipe's training changed ({'; '.join(stale['train'][:4])}); "
                           f"start the new run once without torchrun, or remove {rep.run_dir}, then rerun")
    if rank != 0:  # a DDP rank other than 0 trains and writes nothing else
        if not runner.done("train"):
            rep.train()
        return 0
    runner.start()
    write_json_atomic(rep.out / "recipe.json", recipe.to_dict())
    runner.run()
    if "report" in runner.requested:
        rep.report()  # rewrite with the final timings
        print(f"report: {rep.out / 'report.md'}")
    return 0
