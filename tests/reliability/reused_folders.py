#!/usr/bin/env python
"""Reused output folders: does a rerun into a used folder ever leave a stale result? A table.

    python tests/reliability/reused_folders.py --out /tmp/reliability/reused

With a tiny dataset and two tiny training runs, each case runs a first command into a folder, then a second
command (another checkpoint, seed, episode count, prompt, task list, recipe, or data collected again with
other settings) into the same folder, and the second command alone into a fresh folder. A result file of the
reused folder is stale when it differs from the fresh folder's file of that name (its identity, its job or its
records; ``results.json`` by its records and summary, which hold every number). Files of the first command's
jobs that the second does not ask for are counted apart ("kept"): they hold their own job and identity, and
the second command's results never read them. "changes numbers" says whether the second command's records
differ from the first's at all: only then could a reused result be seen. A command that refuses must leave
the folder as it was. Expected: 0 stale in every row.

Everything runs in this process through ``flowdpt.cli.main`` (what the console script runs).
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import yaml

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

TASKS = "point-goal/angle-000.0,point-goal/angle-009.0,linear-lqr/sys-030,linear-lqr/sys-031"  # all train split
COLLECT = ["--tasks", TASKS, "--episodes", "6", "--histories", "1", "--score-episodes", "2", "--workers", "1"]
TRAIN = {"model": {"n_layers": 1, "n_heads": 2, "d_model": 32, "d_ff": 64, "obs_emb": 15, "act_emb": 15,
                   "rew_emb": 2, "context_len": 8},
         "data": {"weights": "task", "obs_norm": "task"}, "batch_size": 4, "steps": 4, "save_every": 2,
         "log_every": 1, "threads": 1, "device": "cpu"}
RECIPE = {"name": "tiny",
          "suites": {"linear-lqr": {"tasks": "linear-lqr/sys-03[0-3]", "train_episodes": 3, "test_episodes": 1,
                                    "score_episodes": 1, "eval_seeds": 1, "online_episodes": 1}},
          "collect": {"workers": 1},
          "train": {"model": {"n_layers": 1, "n_heads": 1, "d_model": 16, "d_ff": 32, "obs_emb": 7, "act_emb": 7,
                              "rew_emb": 2, "context_len": 8},
                    "data": {"obs_norm": "group"}, "batch_size": 4, "steps": 2, "save_every": 2, "threads": 1},
          "eval": {"workers": 1}}


def cli(argv: list[str]) -> tuple[int, str]:
    """Run one flowdpt command in this process; (exit status, its stdout and stderr)."""
    from flowdpt.cli import main
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        try:
            rc = main(argv)
        except SystemExit as e:
            rc = e.code if isinstance(e.code, int) else 1
    return rc, buf.getvalue()


def must(argv: list[str]) -> str:
    rc, out = cli(argv)
    if rc:
        raise SystemExit(f"setup command failed ({rc}): flowdpt {' '.join(argv)}\n{out[-2000:]}")
    return out


# --------------------------------------------------------------------------------------- what a folder holds
def _tensors(path: Path) -> str:
    """One SHA-256 over a checkpoint's tensors (the file's bytes are not deterministic: its header's order)."""
    import hashlib

    from safetensors.numpy import load_file
    h = hashlib.sha256()
    for k, v in sorted(load_file(str(path)).items()):
        h.update(k.encode() + v.tobytes())
    return h.hexdigest()


def results_view(path: Path) -> dict[str, Any]:
    """What of a results.json holds numbers: everything but the run's arguments, paths and time stamps."""
    d = json.loads(path.read_text())
    return {k: v for k, v in d.items() if k not in ("config", "time", "out", "wall_s", "timings")}


def checkpoint_hash(ck: Path) -> str:
    """The checkpoint part of ``run_identity`` (its files' SHA-256) for the checkpoint ``ck`` resolves to."""
    from flowdpt.evaluation.jobs import run_identity
    return run_identity(ck, seed0=0, steps=None, policy="model", retrieval_lambda=0.0, prompt_select="auto",
                        device="cpu", batch_tasks=16, data=None)["checkpoint"]


def snapshot(folder: Path, eval_dir: str = "") -> dict[str, Any]:
    """{relative path: content} of the result files under ``folder``: each job file, results.json, and for a
    reproduction the final checkpoint's tensors and recipe.json. A job file's identity is kept but for its
    checkpoint hash, which covers config.json and so the run's own paths (two folders never share it); which
    checkpoint made a job file is checked apart (``wrong_checkpoint``)."""
    out: dict[str, Any] = {}
    ev = folder / eval_dir if eval_dir else folder
    for p in sorted((ev / "jobs").glob("*.json")):
        d = json.loads(p.read_text())
        d["identity"] = {k: v for k, v in (d.get("identity") or {}).items() if k != "checkpoint"}
        out[str(p.relative_to(folder))] = d
    if (folder / "results.json").is_file():
        out["results.json"] = results_view(folder / "results.json")
    if (folder / "recipe.json").is_file():
        out["recipe.json"] = json.loads((folder / "recipe.json").read_text())
    ck = folder / "train" / "checkpoints"
    if (ck / "latest").is_file():
        name = (ck / "latest").read_text().strip()
        out["train/checkpoints/latest"] = {"name": name, "tensors": _tensors(ck / name / "model.safetensors")}
    return out


def wrong_checkpoint(folder: Path, eval_dir: str, keys: set[str], ck: Path) -> list[str]:
    """The job files among ``keys`` (relative paths) whose identity names another checkpoint than ``ck``."""
    want = checkpoint_hash(ck)
    bad = []
    for k in sorted(keys):
        if k.startswith((eval_dir + "/" if eval_dir else "") + "jobs/"):
            got = (json.loads((folder / k).read_text()).get("identity") or {}).get("checkpoint")
            if got != want:
                bad.append(k)
    return bad


# ----------------------------------------------------------------------------------------------- one case
@dataclass
class Row:
    case: str
    outcome: str
    stale: int
    kept: int
    changes: str
    files: int
    notes: list[str] = field(default_factory=list)


def outcome_of(rc: int, out: str) -> str:
    if rc:
        err = [ln for ln in out.splitlines() if "error:" in ln]
        return "refused: " + (err[-1].split("error:", 1)[1].strip() if err else f"exit {rc}")
    for ln in out.splitlines():
        if "job(s) run" in ln:
            return "reran: " + ln.split("->")[0].strip()
    for ln in out.splitlines():
        if ln.startswith("recipe changed"):
            return "reran: " + ln.split(":", 1)[-1].strip()
    return "ran"


def compare(case: str, first: dict[str, Any], reused: dict[str, Any], fresh: dict[str, Any] | None,
            outcome: str, other_checkpoint: list[str] = ()) -> Row:
    """Stale files of the reused folder: against the fresh folder after a rerun (and any job file made with
    another checkpoint than the one evaluated), against the folder's own earlier state after a refusal (a
    refusal must change nothing)."""
    if fresh is None:  # refused: the folder must be as it was
        stale = sorted(k for k in set(first) | set(reused) if first.get(k) != reused.get(k))
        return Row(case, outcome, len(stale), 0, "-", len(reused), [f"changed by the refused command: {k}" for k in stale])
    stale = sorted({k for k in fresh if reused.get(k) != fresh[k]} | set(other_checkpoint))
    notes = [f"stale: {k}" + (" (another checkpoint)" if k in other_checkpoint else "") for k in stale]
    kept = [k for k in reused if k not in fresh]
    changes = "yes" if first.get("results.json") != fresh.get("results.json") else "no"
    return Row(case, outcome, len(stale), len(kept), changes, len(fresh), notes)


def eval_case(base: Path, case: str, first: list[str], second: list[str],
              between: Callable[[], None] | None = None) -> Row:
    """``flowdpt eval`` ``first`` into a folder, then ``second`` into it and into a fresh one."""
    d = base / "cases" / case.replace(" ", "-").replace("/", "-")
    shutil.rmtree(d, ignore_errors=True)
    must(["eval", *first, "--out", str(d / "reused")])
    before = snapshot(d / "reused")
    if between:
        between()
    rc, out = cli(["eval", *second, "--out", str(d / "reused")])
    outcome = outcome_of(rc, out)
    if rc:
        return compare(case, before, snapshot(d / "reused"), None, outcome)
    must(["eval", *second, "--out", str(d / "fresh")])
    fresh = snapshot(d / "fresh")
    row = compare(case, before, snapshot(d / "reused"), fresh, outcome,
                  wrong_checkpoint(d / "reused", "", set(fresh), Path(second[0])))
    # the same command once more into the reused folder: its own results are reused, nothing reruns
    rc, out = cli(["eval", *second, "--out", str(d / "reused")])
    if "0 job(s) run" not in out:
        row.notes.append(f"the same command again did not reuse its own results: {outcome_of(rc, out)}")
    return row


# ---------------------------------------------------------------------------------------------- the cases
def setup(base: Path) -> dict[str, Path]:
    """A tiny dataset and two tiny runs (seeds 0 and 1), checkpoints at steps 2 and 4."""
    data, cfg = base / "data", base / "train.yaml"
    cfg.write_text(yaml.safe_dump(TRAIN))
    if not (data / "point-goal").exists():
        must(["collect", *COLLECT, "--out", str(data)])
    runs = {}
    for seed in (0, 1):
        run = base / f"run-seed{seed}"
        if not (run / "checkpoints" / "latest").exists():
            shutil.rmtree(run, ignore_errors=True)
            must(["train", "--config", str(cfg), "--data", str(data), "--out", str(run), "--seed", str(seed),
                  "--no-progress"])
        runs[seed] = run / "checkpoints"
    return {"data": data, "a2": runs[0] / "step-0000002", "a4": runs[0] / "step-0000004",
            "b4": runs[1] / "step-0000004"}


def ev(ck: Path, *extra: str, mode: str = "online", tasks: str = "train", episodes: int = 1, seeds: int = 2,
       steps: int = 4) -> list[str]:
    """``flowdpt eval``'s arguments but --out."""
    return [str(ck), "--tasks", tasks, "--mode", mode, "--episodes", str(episodes), "--seeds", str(seeds),
            "--steps", str(steps), "--device", "cpu", *extra]


def eval_rows(base: Path, p: dict[str, Path]) -> list[Row]:
    a2, a4, b4, data = p["a2"], p["a4"], p["b4"], str(p["data"])

    copy = base / "data-recollected"  # a copy of the dataset, collected again between the two commands
    shutil.rmtree(copy, ignore_errors=True)
    shutil.copytree(data, copy)

    def recollect() -> None:  # the same tasks with other settings: the prompts' histories change
        args = COLLECT.copy()
        args[args.index("--episodes") + 1] = "7"
        must(["collect", *args, "--out", str(copy), "--overwrite"])

    dataset = ("--prompt-source", "dataset", "--data", data, "--prompt-size", "6")
    again = ("--prompt-source", "dataset", "--data", str(copy), "--prompt-size", "6")
    off = {"mode": "offline"}
    return [
        eval_case(base, "checkpoint: another step", ev(a2), ev(a4)),
        eval_case(base, "checkpoint: another run", ev(a4), ev(b4)),
        eval_case(base, "eval seed", ev(a4), ev(a4, "--seed", "1")),
        eval_case(base, "seed count", ev(a4), ev(a4, seeds=3)),
        eval_case(base, "episodes", ev(a4), ev(a4, episodes=2)),
        eval_case(base, "Heun steps", ev(a4), ev(a4, steps=8)),
        eval_case(base, "action mix", ev(a4, **off), ev(a4, "--retrieval-lambda", "1", **off)),
        eval_case(base, "mode", ev(a4), ev(a4, **off)),
        eval_case(base, "prompt size", ev(a4, "--prompt-size", "4", **off), ev(a4, "--prompt-size", "8", **off)),
        eval_case(base, "prompt source", ev(a4, "--prompt-size", "6", **off), ev(a4, *dataset, **off)),
        eval_case(base, "prompt task (+ other task's)", ev(a4, **off), ev(a4, "--other-prompt", **off)),
        eval_case(base, "task list: other tasks", ev(a4, tasks="point-goal/*"), ev(a4, tasks="linear-lqr/*")),
        eval_case(base, "task list: more tasks", ev(a4, tasks="point-goal/*"), ev(a4)),
        eval_case(base, "data recollected (dataset prompts)", ev(a4, *again, **off), ev(a4, *again, **off),
                  between=recollect),
    ]


def _recipe(base: Path, name: str, changes: dict[str, Any]) -> str:
    d = json.loads(json.dumps(RECIPE))
    for path, value in changes.items():
        *head, last = path.split(".")
        node = d
        for k in head:
            node = node.setdefault(k, {})
        node[last] = value
    p = base / "recipes" / f"{name}.yaml"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(yaml.safe_dump(d))
    return str(p)


def reproduce_rows(base: Path) -> list[Row]:
    """One folder taken through a chain of recipes, as a user would; each rerun compared with a fresh
    reproduction of its recipe."""
    folder = base / "reproduce" / "reused"
    shutil.rmtree(base / "reproduce", ignore_errors=True)
    must(["reproduce", "--recipe", _recipe(base, "r0", {}), "--out", str(folder), "--no-progress"])
    steps = [
        ("recipe: eval section", {"eval.seed": 1, "suites.linear-lqr.eval_seeds": 2}, None),
        ("recipe: train section, --stage evaluate", {"eval.seed": 1, "suites.linear-lqr.eval_seeds": 2,
                                                     "train.steps": 4}, ["--stage", "evaluate"]),
        ("recipe: train section", {"eval.seed": 1, "suites.linear-lqr.eval_seeds": 2, "train.steps": 4}, None),
        ("recipe: data settings", {"eval.seed": 1, "suites.linear-lqr.eval_seeds": 2, "train.steps": 4,
                                   "suites.linear-lqr.train_episodes": 5}, None),
        ("recipe: a suite's eval field", {"eval.seed": 1, "suites.linear-lqr.eval_seeds": 2, "train.steps": 4,
                                          "suites.linear-lqr.online_episodes": 2}, None),
    ]
    rows = []
    for k, (case, changes, stages) in enumerate(steps, 1):
        recipe = _recipe(base, f"r{k}", changes)
        before = snapshot(folder, "eval")
        rc, out = cli(["reproduce", "--recipe", recipe, "--out", str(folder), "--no-progress", *(stages or [])])
        outcome = outcome_of(rc, out)
        if rc:
            rows.append(compare(case, before, snapshot(folder, "eval"), None, outcome))
            continue
        fresh = base / "reproduce" / f"fresh-{k}"
        must(["reproduce", "--recipe", recipe, "--out", str(fresh), "--no-progress"])
        theirs = snapshot(fresh, "eval")
        rows.append(compare(case, before, snapshot(folder, "eval"), theirs, outcome,
                            wrong_checkpoint(folder, "eval", set(theirs), folder / "train")))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="/tmp/reliability/reused", help="work folder (reused by a rerun)")
    ap.add_argument("--only", choices=["eval", "reproduce"], help="run only the flowdpt eval or reproduce cases")
    a = ap.parse_args(argv)
    base = Path(a.out)
    base.mkdir(parents=True, exist_ok=True)
    rows = [] if a.only == "reproduce" else eval_rows(base, setup(base))
    rows += [] if a.only == "eval" else reproduce_rows(base)
    from flowdpt.console import print_table
    print_table([vars(r) for r in rows], ["case", "outcome", "stale", "kept", "changes", "files"])
    for r in rows:
        for n in r.notes:
            print(f"  {r.case}: {n}")
    stale = sum(r.stale for r in rows)
    print(f"{len(rows)} cases, {stale} stale result file(s); 'kept': the first command's other job files, "
          f"not read by the second's results")
    return 1 if stale or any(r.notes for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
