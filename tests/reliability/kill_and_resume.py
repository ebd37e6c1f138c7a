#!/usr/bin/env python
"""Kill tests: flowdpt's resumable commands are killed with SIGKILL (the whole process tree) at seeded random
moments and rerun, unchanged, until they finish; the result must equal an uninterrupted run's.

    python tests/reliability/kill_and_resume.py --kills 20 --seed 0 --out /tmp/reliability/kill

Commands (``--commands``, comma-separated; default all):

* ``collect``, ``train`` (``--resume``), ``eval``: every dataset array; the final checkpoint bit for bit (weights,
  optimizer, scheduler, RNG states) on CPU; every evaluation record.
* ``train-workers``: ``train --resume`` with two DataLoader worker processes (``data.num_workers``).
* ``ddp``: ``torchrun --standalone --nproc-per-node 2 -m flowdpt.cli train --resume`` on gloo, CPU. torchrun
  starts each rank in a session of its own, so a kill of the process group alone would leave the ranks running;
  every kill here takes the whole tree, as a batch system's kill of the job's cgroup does.
* ``merge``, ``merge-xdev``: ``data merge --move`` of two shards; ``-xdev`` has the shards on another file system
  (/dev/shm), where a move is copy, fsync, rename, then removal of the source. ``--move`` consumes its sources, so
  they are made afresh at the start of each round only, never between its kills.
* ``convert``: ``convert from-authors`` of a checkpoint in the authors' layout (made here by ``to_authors`` from a
  random-weight model). A rerun after a kill that came once the conversion was complete is refused (convert
  never writes into a non-empty folder); that counts as finished, and the output is compared as any other.
* ``reproduce``: a four-stage recipe (collect, train, evaluate, report) on five point-goal tasks; each kill is
  attributed to the stage that was running (from the stage lines in the log).
* ``ablate``: ``ablate head`` (flow against Gaussian head: collect, two trainings, evaluate, belief, report) on
  ``detour-mini``, three of the built-in detour tasks registered as a family by a plugin file, so that a run
  takes seconds.

Each command runs in rounds: a fresh output directory, up to ``--per-round`` kills, then a run left to finish,
then the comparison, which names every difference (a missing or extra file, anywhere: no lock, ``.tmp``,
``.partial`` or ``.merging`` left). Rounds go on until the command has been killed ``--kills`` times. A fifth of
the kills land anywhere in the start-up (before the uninterrupted run's first write under its output
directory), the others anywhere in the work (timed from the command's first write), so they hit imports, the
work, checkpoint saves, file renames and final writes, however slowly a loaded machine starts Python and torch.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:  # compare with this checkout's readers, whatever flowdpt is installed
    sys.path.insert(0, str(REPO))
from flowdpt.errors import FlowDPTError  # noqa: E402 (after the path)
TASKS = "point-goal/angle-0[0-4]*,linear-lqr/sys-03[0-3]"  # the smoke recipe's 12 tasks
TRAIN_YAML = """\
model: {n_layers: 1, n_heads: 2, d_model: 32, d_ff: 64, obs_emb: 15, act_emb: 15, rew_emb: 2, context_len: 16}
data: {weights: domain, obs_norm: group, num_workers: WORKERS}
optim: {lr: 1.0e-3, warmup_ratio: 0.05}
batch_size: 8
steps: STEPS
save_every: SAVE
log_every: 1
keep_checkpoints: 2
threads: 1
device: cpu
"""
RECIPE_YAML = """\
name: kill-tiny
suites:
  point-goal: {tasks: "point-goal/angle-0[0-2]*", train_episodes: EPISODES, test_episodes: 2, score_episodes: 3,
               eval_seeds: 1, online_episodes: 2, eval_train_tasks: 1, eval_test_tasks: 1}
collect: {workers: 1}
train:
  model: {n_layers: 1, n_heads: 2, d_model: 32, d_ff: 64, obs_emb: 15, act_emb: 15, rew_emb: 2, context_len: 16,
          flow_steps: 4}
  data: {weights: domain, obs_norm: group}
  optim: {lr: 1.0e-3, warmup_ratio: 0.05}
  batch_size: 8
  steps: STEPS
  save_every: 10
  log_every: 5
  threads: 1
  device: cpu
eval: {workers: 1, prompt_source: dataset, device: cpu, batch_tasks: 1}
"""
ABLATE_YAML = """\
model: {n_layers: 1, n_heads: 2, d_model: 32, d_ff: 64, obs_emb: 15, act_emb: 15, rew_emb: 2, context_len: 16,
        flow_steps: 4}
optim: {lr: 1.0e-3}
batch_size: 8
threads: 1
device: cpu
"""
DETOUR_MINI = '''\
"""detour-mini: three tasks of the built-in detour family (its environment and demonstrator; two training
tasks and one held out) as a family of their own, so that `flowdpt ablate head --family detour-mini` takes
seconds."""
from flowdpt.tasks import register_family, select_tasks

register_family("detour-mini", [t.replace(name=t.name.split("/", 1)[1], aliases=())
                                for t in select_tasks("detour/angle-0[01]*")])
'''
SHM = Path("/dev/shm")


@dataclass
class Sizes:
    """How big each command's run is: seconds of work each, so that kills land inside the work."""

    episodes: int = 150
    histories: int = 2
    steps: int = 200
    save_every: int = 10
    eval_episodes: int = 2
    eval_seeds: int = 2
    heun_steps: int = 4
    workers_steps: int = 100
    ddp_steps: int = 60
    merge_tasks: int = 32          # tasks in the two shards (copies of the collected ones under other names)
    convert_d_model: int = 512     # the authors' checkpoint: 4 layers of this width (~50 MB of weights)
    reproduce_episodes: int = 100
    reproduce_steps: int = 40
    ablate_steps: int = 40


@dataclass
class Command:
    """One command under test. ``argv``: its arguments, ``{out}`` the round's output folder and ``{src}`` its
    inputs' (``prepare`` makes them at the start of a round); ``where``: the part of the work a kill hit, read
    from the round folder and the killed attempt's output; ``finished``: whether a failed rerun means that the
    work was complete before the kill; ``stages``, ``progress``: kills are spread over these (see ``pick_kill``)."""

    argv: list[str]
    compare: Callable[[Path, Path], list[str]]
    needs: tuple[str, ...] = ()
    launcher: tuple[str, ...] = ("-m", "flowdpt.cli")
    prepare: Callable[[Path], None] | None = None
    src: Callable[[Path], Path] | None = None
    where: Callable[[Path, str], str] | None = None
    finished: Callable[[int, str], bool] | None = None
    stages: tuple[str, ...] = ()   # the stages whose "[stage]" lines time a share of the kills each
    progress: Callable[[Path], int] | None = None  # units of work done (tasks merged), to kill after a number
    units: int = 0                 # ... of them out of this many


TRAINING = ("train", "train-workers", "ddp")  # each kill's steps redone are counted
NAMES = ("collect", "train", "eval", "train-workers", "ddp", "merge", "merge-xdev", "convert", "reproduce", "ablate")


def other_file_system(base: Path) -> bool:
    return SHM.is_dir() and os.access(SHM, os.W_OK) and os.stat(SHM).st_dev != os.stat(base).st_dev


def commands(base: Path, s: Sizes) -> dict[str, Command]:
    """Every command under test; a command's inputs are written under ``base`` (or made from the reference
    output of the commands it ``needs``) before its first run."""
    ref = base / "ref"
    for name, workers, steps in (("train", 0, s.steps), ("train-workers", 2, s.workers_steps), ("ddp", 0, s.ddp_steps)):
        (base / f"{name}.yaml").write_text(TRAIN_YAML.replace("STEPS", str(steps)).replace(
            "SAVE", str(s.save_every)).replace("WORKERS", str(workers)))
    (base / "recipe.yaml").write_text(RECIPE_YAML.replace("EPISODES", str(s.reproduce_episodes)).replace(
        "STEPS", str(s.reproduce_steps)))
    (base / "ablate.yaml").write_text(ABLATE_YAML)
    (base / "detour_mini.py").write_text(DETOUR_MINI)
    shm = SHM / f"flowdpt-kill-{hashlib.sha256(str(base.resolve()).encode()).hexdigest()[:10]}"

    def train(name: str) -> list[str]:
        return ["train", "--config", str(base / f"{name}.yaml"), "--data", str(ref / "collect"), "--out", "{out}",
                "--resume", "--no-progress"]

    def shards(where: Path) -> Callable[[Path], Path]:
        return lambda out: where / f"{out.parent.name}-{out.name}.src"

    def merge(src_of: Callable[[Path], Path]) -> Command:
        return Command(["data", "merge", "--move", "{out}", "{src}/shard-0", "{src}/shard-1"],
                       lambda a, b: compare_merges(a, b, src_of(b)), needs=("collect",),
                       prepare=lambda out: make_shards(ref / "collect", src_of(out), s.merge_tasks), src=src_of,
                       where=lambda out, _: merge_progress(out, s.merge_tasks), progress=merged_count,
                       units=s.merge_tasks)

    cmds = {
        "collect": Command(["collect", "--tasks", TASKS, "--out", "{out}", "--episodes", str(s.episodes),
                            "--histories", str(s.histories), "--score-episodes", "5", "--workers", "1", "--seed", "0"],
                           compare_datasets),
        "train": Command(train("train"), compare_runs, needs=("collect",)),
        "eval": Command(["eval", str(ref / "train"), "--tasks", "all", "--mode", "online", "--episodes",
                         str(s.eval_episodes), "--seeds", str(s.eval_seeds), "--workers", "1", "--batch-tasks", "1",
                         "--steps", str(s.heun_steps), "--device", "cpu", "--out", "{out}"],
                        compare_evals, needs=("train",)),
        "train-workers": Command(train("train-workers"), compare_runs, needs=("collect",)),
        "ddp": Command(train("ddp"), compare_runs, needs=("collect",),
                       launcher=("-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m",
                                 "flowdpt.cli")),
        "merge": merge(shards(base / "shards")),
        "merge-xdev": merge(shards(shm)),
        "convert": Command(["convert", "from-authors", str(base / "authors"), "--out", "{out}/ck"],
                           compare_conversions, prepare=lambda out: make_authors(base, s.convert_d_model),
                           where=lambda out, _: convert_progress(out), finished=convert_was_complete),
        "reproduce": Command(["reproduce", "--recipe", str(base / "recipe.yaml"), "--out", "{out}", "--no-progress"],
                             compare_reproductions, where=lambda out, log: stage_in_log(log, REPRODUCE_STAGES),
                             stages=REPRODUCE_STAGES),
        "ablate": Command(["--plugin", str(base / "detour_mini.py"), "ablate", "head", "--family", "detour-mini",
                           "--config", str(base / "ablate.yaml"), "--steps", str(s.ablate_steps), "--out", "{out}",
                           "--no-progress"],
                          compare_ablations, where=lambda out, log: stage_in_log(log, ABLATE_STAGES),
                          stages=ABLATE_STAGES),
    }
    if not other_file_system(base):
        del cmds["merge-xdev"]
    return cmds


# ------------------------------------------------------------------------------------------ inputs
def make_shards(collected: Path, src: Path, n: int) -> None:
    """Two shards of ``n`` complete tasks together: copies of the collected tasks, each under a folder name of
    its own (the task JSON renamed with it), alternating between the shards."""
    from flowdpt.data.format import find_task_dirs, metadata_path
    tasks = list(find_task_dirs(collected))
    shutil.rmtree(src, ignore_errors=True)
    for i in range(n):
        t = tasks[i % len(tasks)]
        d = src / f"shard-{i % 2}" / t.parent.name / f"c{i:02d}-{t.name}"
        shutil.copytree(t, d)
        (d / f"{t.name}.json").rename(metadata_path(d))


def make_authors(base: Path, d_model: int) -> None:
    """An authors'-layout checkpoint (model.pth, config.json, metadata.json) in ``base/authors``: a
    random-weight 4-layer model of the collected groups, saved as a flowdpt checkpoint and written out by
    ``to_authors`` (once; every round converts the same files)."""
    out = base / "authors"
    if (out / "metadata.json").exists():
        return
    import torch

    from flowdpt.interop import to_authors
    from flowdpt.model import build_model
    from flowdpt.model.config import ModelConfig
    from flowdpt.training.checkpoint import save_checkpoint
    meta = {"point-goal/angle-000.0": ("point-goal", 2, 2), "linear-lqr/sys-030": ("linear-lqr", 4, 2)}
    groups = {g: [o, a] for g, o, a in meta.values()}
    emb = (d_model - 2) // 2
    cfg = ModelConfig(n_layers=4, n_heads=8, d_model=d_model, d_ff=4 * d_model, obs_emb=emb, act_emb=emb,
                      rew_emb=d_model - 2 * emb, context_len=16, groups=groups)
    torch.manual_seed(0)
    metadata = {t: {"group_name": g, "observation_shape": {"proprio": [o]}, "action_dim": a, "obs_mean": [0.0] * o,
                    "obs_std": [1.0] * o, "reward_scale": 1.0} for t, (g, o, a) in meta.items()}
    ck = save_checkpoint(base / "authors-src", build_model(cfg), {"model": cfg.to_dict()}, metadata, latest=False)
    shutil.rmtree(out, ignore_errors=True)
    to_authors(ck, out)


# ------------------------------------------------------------------------------------------ running
def _procs() -> dict[int, int]:
    """pid -> parent pid of every process (Linux /proc)."""
    res = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    res[int(d)] = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):  # gone meanwhile
                pass
    return res


def _descendants(pid: int) -> set[int]:
    kids: dict[int, list[int]] = {}
    for p, pp in _procs().items():
        kids.setdefault(pp, []).append(p)
    found, todo = set(), [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            if c not in found:
                found.add(c)
                todo.append(c)
    return found


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def kill_tree(p: subprocess.Popen) -> None:
    """SIGKILL the process, its group and every descendant, those in sessions of their own included (torchrun's
    ranks), as a batch system's kill of a job does. Everything is stopped first, so that nothing forks or loses
    its parent while the tree is read; returns once every one of them is gone."""
    stopped: set[int] = set()
    try:
        os.killpg(p.pid, signal.SIGSTOP)
    except ProcessLookupError:
        pass
    while True:
        new = ({p.pid} | _descendants(p.pid)) - stopped
        if not new:
            break
        for q in new:
            try:
                os.kill(q, signal.SIGSTOP)
            except ProcessLookupError:
                pass
        stopped |= new
    try:
        os.killpg(p.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    for q in stopped:
        try:
            os.kill(q, signal.SIGKILL)
        except ProcessLookupError:
            pass
    p.wait()
    deadline = time.time() + 30
    while time.time() < deadline and any(_alive(q) for q in stopped - {p.pid}):
        time.sleep(0.02)


def start(cmd: Command, out: Path, log: Path, env: dict[str, str]) -> subprocess.Popen:
    """The real CLI in a session of its own (so that the kill takes its children and nothing else)."""
    src = str(cmd.src(out)) if cmd.src else ""
    args = [a.replace("{out}", str(out)).replace("{src}", src) for a in cmd.argv]
    with open(log, "ab") as f:
        return subprocess.Popen([sys.executable, *cmd.launcher, *args], cwd=REPO, env=env, stdout=f,
                                stderr=subprocess.STDOUT, start_new_session=True)


def _wrote_since(out: Path, t: float) -> bool:
    """Whether anything under ``out`` was written after time ``t`` (the command has got to its work)."""
    try:
        return any(q.stat().st_mtime > t for q in out.rglob("*"))
    except OSError:  # a file renamed or removed during the scan
        return False


@dataclass
class Attempt:
    killed: bool
    rc: int
    wall: float
    first: float | None                  # seconds until its first write under its output folder
    marks: dict[str, float]              # seconds until each stage's first line in its output
    text: str                            # what it printed


def run_attempt(cmd: Command, out: Path, log: Path, env: dict[str, str], kill: tuple | None,
                timeout: float) -> Attempt:
    """Run once. ``kill``: ("start", s) SIGKILLs the process tree s seconds after the start, ("work", s) s
    seconds after the command first writes under ``out``, ("stage", X, s) s seconds after it prints stage X's
    line, ("count", k) once ``k`` units of its work are done (polled every half millisecond); None lets it
    finish."""
    seen = log.stat().st_size if log.exists() else 0
    t0, w0 = time.perf_counter(), time.time()
    p = start(cmd, out, log, env)
    first, marks, killed = None, {}, False
    deadline = (t0 + kill[1]) if kill and kill[0] == "start" else None
    counting = bool(kill) and kill[0] == "count"
    while True:
        rc = p.poll()
        now = time.perf_counter()
        if rc is not None:
            break
        if counting:
            if cmd.progress(out) >= kill[1]:
                first, deadline = first if first is not None else now - t0, now
        elif first is None and _wrote_since(out, w0):
            first = now - t0
            if kill and kill[0] == "work":
                deadline = now + kill[1]
        if cmd.stages:
            for x in stages_in(log.read_bytes()[seen:].decode(errors="replace"), cmd.stages):
                if x not in marks:
                    marks[x] = now - t0
                    if kill and kill[0] == "stage" and kill[1] == x:
                        deadline = now + kill[2]
        if (deadline is not None and now >= deadline) or now - t0 > timeout:
            kill_tree(p)
            killed, rc = now - t0 <= timeout, -9 if now - t0 <= timeout else -999
            break
        time.sleep(0.0005 if counting else 0.05)
    return Attempt(killed, rc, time.perf_counter() - t0, first, marks, log.read_bytes()[seen:].decode(errors="replace"))


def pick_kill(rng: random.Random, ref: dict[str, Any], cmd: Command, out: Path) -> tuple:
    """A fifth of the kills anywhere in the start-up, the others anywhere in the work, timed from the command's
    first write (so that a loaded machine's slow start-up does not take every kill); for a command with stages,
    in a stage drawn at random, timed from its line, so that every stage gets kills however short it is; for a
    command whose work comes in units (a merge's tasks, each a few milliseconds), half of them after a number of
    units drawn among those still to do."""
    if rng.random() < 0.2:
        return ("start", rng.uniform(0, ref["first"]))
    done = cmd.progress(out) if cmd.progress else 0
    if cmd.progress and done < cmd.units - 1 and rng.random() < 0.5:
        return ("count", rng.randint(done + 1, cmd.units - 1))
    marks = sorted((t, x) for x, t in ref["marks"].items())
    if cmd.stages and marks:
        k = rng.randrange(len(marks))
        end = marks[k + 1][0] if k + 1 < len(marks) else ref["wall"]
        return ("stage", marks[k][1], rng.uniform(0, end - marks[k][0]))
    return ("work", rng.uniform(0, ref["wall"] - ref["first"]))


# ----------------------------------------------------------------------------------- where a kill landed
REPRODUCE_STAGES = ("collect", "train", "evaluate", "report")


ABLATE_STAGES = ("collect", "train", "evaluate", "belief", "report")  # "[train flow]", "[belief gaussian]", ...


def stages_in(log: str, stages: tuple[str, ...]) -> list[str]:
    """The ``[stage]`` lines of a command's output, in order."""
    return re.findall(r"^\[(" + "|".join(stages) + r")[\] ]", log, flags=re.MULTILINE)


def stage_in_log(log: str, stages: tuple[str, ...]) -> str:
    """The stage whose ``[stage]`` line came last in a killed attempt's output ("start-up" before any)."""
    hits = stages_in(log, stages)
    return hits[-1] if hits else "start-up"


def merged_count(out: Path) -> int:
    """Tasks in place in a merge's output (``domain/task``; temp folders start with a dot), cheaply."""
    n = 0
    try:
        for dom in os.scandir(out):
            if dom.is_dir() and not dom.name.startswith("."):
                n += sum(1 for t in os.scandir(dom.path) if not t.name.startswith("."))
    except OSError:  # not there yet, or renamed meanwhile
        pass
    return n


def merge_progress(out: Path, n: int) -> str:
    k = merged_count(out)
    return "none moved" if k == 0 else "all moved" if k >= n else "part moved"


def convert_progress(out: Path) -> str:
    ck = out / "ck"
    if (ck / "model.safetensors").exists():
        return "complete"
    if list(out.glob("ck.*.tmp")):
        return "writing"
    return "locked" if ck.exists() else "start-up"


def convert_was_complete(rc: int, log: str) -> bool:
    return rc == 2 and "already exists and is not an empty folder" in log


# ----------------------------------------------------------------------------------------- comparisons
def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() or (p.is_dir() and not any(p.iterdir()))}


def _file_sets(ref: Path, got: Path) -> list[str]:
    fa, fb = _files(ref), _files(got)
    return [f"extra file {x}" for x in sorted(fb - fa)] + [f"missing file {x}" for x in sorted(fa - fb)]


def _swap(x: Any, old: str, new: str) -> Any:
    """``x`` with ``old`` replaced by ``new`` in every string (a round's own folder by the reference's)."""
    if isinstance(x, str):
        return x.replace(old, new)
    if isinstance(x, dict):
        return {k: _swap(v, old, new) for k, v in x.items()}
    if isinstance(x, list):
        return [_swap(v, old, new) for v in x]
    return x


def _json(path: Path, roots: tuple[Path, Path] | None = None) -> Any:
    """A JSON file's content; under ``roots`` (reference, round) the round's paths read as the reference's."""
    j = json.loads(path.read_text())
    return _swap(j, str(roots[1]), str(roots[0])) if roots else j


def _first_diff(a: Any, b: Any, where: str = "") -> str:
    """The path of the first value that differs between two JSON values (for a message that names it)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            if k not in a or k not in b:
                return f"{where}.{k}"
            if a[k] != b[k]:
                return _first_diff(a[k], b[k], f"{where}.{k}")
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            if x != y:
                return _first_diff(x, y, f"{where}[{i}]")
    return where or "."


def _json_equal(name: str, a: Any, b: Any) -> list[str]:
    return [] if a == b else [f"{name} differs at {_first_diff(a, b)}"]


def compare_datasets(ref: Path, got: Path) -> list[str]:
    """Every file present in both and no other; every HDF5 group, array (dtype, shape, values) and attribute
    equal; the metadata JSON equal but for the collection's wall-clock fields."""
    import h5py
    import numpy as np
    diffs = _file_sets(ref, got)
    for rel in sorted(_files(ref) & _files(got)):
        a, b = ref / rel, got / rel
        if rel.endswith(".h5"):
            try:
                with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
                    na, nb = [], []
                    fa.visit(na.append)
                    fb.visit(nb.append)
                    if na != nb:
                        diffs.append(f"{rel}: objects differ")
                        continue
                    for n in na:
                        x, y = fa[n], fb[n]
                        if isinstance(x, h5py.Dataset):
                            if x.dtype != y.dtype or x.shape != y.shape or not np.array_equal(x[()], y[()]):
                                diffs.append(f"{rel}:{n}: array differs")
                    if dict(fa.attrs) != dict(fb.attrs):
                        diffs.append(f"{rel}: attributes differ")
            except OSError as e:
                diffs.append(f"{rel}: unreadable ({e})")
        elif rel.endswith(".json"):
            ja, jb = json.loads(a.read_text()), json.loads(b.read_text())
            for j in (ja, jb):
                for k in ("seconds", "steps_per_second"):
                    (j.get("collection") or {}).pop(k, None)
            if ja != jb:
                diffs.append(f"{rel}: metadata differs")
        elif a.read_bytes() != b.read_bytes():
            diffs.append(f"{rel}: bytes differ")
    return diffs


def _equal(x: Any, y: Any) -> bool:
    import torch
    if torch.is_tensor(x) or torch.is_tensor(y):
        return torch.is_tensor(x) and torch.is_tensor(y) and x.dtype == y.dtype and x.shape == y.shape and \
            bool(torch.equal(x, y))
    if isinstance(x, dict):
        return isinstance(y, dict) and x.keys() == y.keys() and all(_equal(x[k], y[k]) for k in x)
    if isinstance(x, (list, tuple)):
        return type(x) is type(y) and len(x) == len(y) and all(_equal(a, b) for a, b in zip(x, y))
    return x == y


def compare_tensors(name: str, a: Path, b: Path) -> list[str]:
    from safetensors.torch import load_file
    ta, tb = load_file(a), load_file(b)
    if ta.keys() != tb.keys():
        return [f"{name}: tensor names differ ({sorted(set(ta) ^ set(tb))[:3]})"]
    bad = [k for k in sorted(ta) if not _equal(ta[k], tb[k])]
    return [f"{name}: weights differ ({', '.join(bad[:3])}{', ...' if len(bad) > 3 else ''})"] if bad else []


def compare_metrics(ref: Path, got: Path) -> list[str]:
    """metrics.jsonl: the same steps, each once, no torn row; the values equal but for the wall-clock ones,
    where every resume point is a log step (``save_every`` a multiple of ``log_every``), so that no row
    averages steps of two runs."""
    def rows(p: Path) -> list[dict] | str:
        try:
            return [json.loads(x) for x in p.read_text().splitlines()]
        except (OSError, ValueError) as e:
            return f"metrics.jsonl unreadable ({e})"
    ra, rb = rows(ref / "metrics.jsonl"), rows(got / "metrics.jsonl")
    if isinstance(rb, str) or isinstance(ra, str):
        return [rb if isinstance(rb, str) else ra]
    sa, sb = [r.get("step") for r in ra], [r.get("step") for r in rb]
    if sa != sb:
        dup = sorted({x for x in sb if sb.count(x) > 1})
        return [f"metrics.jsonl logs {len(sb)} rows (steps {sb[:3]}...{sb[-2:]}), the uninterrupted run {len(sa)}"
                + (f"; steps logged twice: {dup[:5]}" if dup else "")]
    cfg = json.loads((got / "train_config.json").read_text())
    if cfg["save_every"] % cfg["log_every"]:
        return []
    for r in ra + rb:
        r.pop("time", None)
        r.pop("tokens_per_s", None)
    bad = [a["step"] for a, b in zip(ra, rb) if a != b]
    return [f"metrics.jsonl: rows of steps {bad[:5]} differ"] if bad else []


def compare_runs(ref: Path, got: Path, roots: tuple[Path, Path] | None = None) -> list[str]:
    """The final checkpoint: same name, weights bit-identical, training state (optimizer, scheduler, step,
    RNG) identical, config (but out_dir) and metadata equal; the same checkpoints kept, nothing else left;
    metrics.jsonl (``compare_metrics``). ``roots``: the folders holding the two runs, whose paths in the config
    are read as equal."""
    import torch

    from flowdpt.training.checkpoint import resolve_checkpoint
    diffs = []
    ka = sorted(p.name for p in (ref / "checkpoints").iterdir())
    kb = sorted(p.name for p in (got / "checkpoints").iterdir()) if (got / "checkpoints").is_dir() else []
    if ka != kb:
        diffs.append(f"checkpoints/ holds {kb}, the uninterrupted run {ka}")
    try:
        ca, cb = resolve_checkpoint(ref), resolve_checkpoint(got)
    except FlowDPTError as e:
        return diffs + [f"no final checkpoint ({e})"]
    if ca.name != cb.name:
        diffs.append(f"final checkpoint {cb.name}, expected {ca.name}")
    diffs += compare_tensors("model.safetensors", ca / "model.safetensors", cb / "model.safetensors")
    sa = torch.load(ca / "training_state.pt", weights_only=True)
    sb = torch.load(cb / "training_state.pt", weights_only=True)
    for k in sorted(set(sa) | set(sb)):
        if not _equal(sa.get(k), sb.get(k)):
            diffs.append(f"training_state.pt: {k} differs")
    roots = roots or (ref, got)
    cfa, cfb = _json(ca / "config.json"), _json(cb / "config.json", roots)
    for c in (cfa, cfb):  # the file checksums differ: safetensors writes its header's metadata map in any
        c.pop("out_dir", None)  # order and torch.save a random serialization id; the contents are compared above
        c.pop("checksums", None)
    diffs += _json_equal("config.json", cfa, cfb)
    diffs += _json_equal("metadata.json", _json(ca / "metadata.json"), _json(cb / "metadata.json", roots))
    return diffs + compare_metrics(ref, got)


def compare_evals(ref: Path, got: Path) -> list[str]:
    """Every job's records equal, the same job files and no others, results.json equal but for its time
    stamp and output path."""
    diffs = []
    ja = {p.name: json.loads(p.read_text()) for p in (ref / "jobs").glob("*")}
    jb = {p.name: json.loads(p.read_text()) for p in (got / "jobs").glob("*")}
    if ja.keys() != jb.keys():
        diffs.append(f"job files differ: {sorted(set(ja) ^ set(jb))[:3]}")
    diffs += [f"jobs/{k}: records differ" for k in sorted(set(ja) & set(jb)) if ja[k] != jb[k]]
    ra, rb = (json.loads((d / "results.json").read_text()) for d in (ref, got))
    for r in (ra, rb):
        r.pop("time", None)
        r.get("config", {}).pop("out", None)
    if ra != rb:
        diffs.append("results.json differs")
    return diffs


def compare_jobs(ref: Path, got: Path, checkpoint: Path, data: Path | None) -> list[str]:
    """The job files of an evaluation made with a checkpoint of its own: the same files, each job's records
    equal, its identity equal but for the checkpoint's and the data's hashes (the files' bytes differ between two
    runs, see ``compare_runs``), which must be those of this run's final checkpoint and data: no record is a
    leftover of a checkpoint that a resumed run replaced."""
    from flowdpt.evaluation.jobs import EvalJob, data_identity, run_identity
    ja = {p.name: json.loads(p.read_text()) for p in (ref / "jobs").glob("*")}
    jb = {p.name: json.loads(p.read_text()) for p in (got / "jobs").glob("*")}
    diffs = [f"jobs/ lacks {k}" for k in sorted(set(ja) - set(jb))] + \
        [f"jobs/ has an extra {k}" for k in sorted(set(jb) - set(ja))]
    ck = run_identity(checkpoint, seed0=0, steps=None, policy="model", retrieval_lambda=0.0, prompt_select="auto",
                      device="cpu", batch_tasks=1, data=None)["checkpoint"]
    dat = data_identity(data, [EvalJob(**j["job"]) for j in jb.values()])
    for k in sorted(set(ja) & set(jb)):
        a, b = ja[k], jb[k]
        if a["records"] != b["records"] or a["job"] != b["job"]:
            diffs.append(f"jobs/{k}: records differ")
        ia, ib = dict(a["identity"]), dict(b["identity"])
        if ib.pop("checkpoint") != ck:
            diffs.append(f"jobs/{k}: made with another checkpoint than the run's final one")
        if ib.pop("data") != dat:
            diffs.append(f"jobs/{k}: made with other data than the run's")
        ia.pop("checkpoint"), ia.pop("data")
        diffs += _json_equal(f"jobs/{k} identity", ia, ib)
    return diffs


def _text_without(path: Path, section: str) -> str:
    """A markdown file without one ``## section`` (up to the next heading)."""
    return re.sub(rf"^## {re.escape(section)}\n.*?(?=^## |\Z)", "", path.read_text(), flags=re.MULTILINE | re.DOTALL)


def compare_reproductions(ref: Path, got: Path) -> list[str]:
    """A whole ``reproduce`` folder: the same files and no others; the data (``compare_datasets``), the
    training run (``compare_runs``), the evaluation's job files (``compare_jobs``); results.json, recipe.json and
    stages.json equal; report.md equal but for its wall-time table; the figures byte for byte."""
    from flowdpt.training.checkpoint import resolve_checkpoint
    diffs = _file_sets(ref, got)
    diffs += [f"data/{x}" for x in compare_datasets(ref / "data", got / "data")]
    diffs += [f"train/{x}" for x in compare_runs(ref / "train", got / "train", (ref, got))]
    try:
        diffs += [f"eval/{x}" for x in compare_jobs(ref / "eval", got / "eval", resolve_checkpoint(got / "train"),
                                                    got / "data")]
    except (FlowDPTError, OSError, ValueError, KeyError) as e:
        diffs.append(f"eval: not comparable ({e})")
    for f in ("results.json", "recipe.json", "stages.json"):
        if (got / f).exists() and (ref / f).exists():
            diffs += _json_equal(f, _json(ref / f), _json(got / f, (ref, got)))
    if (got / "report.md").exists() and _text_without(ref / "report.md", "Wall time") != \
            _text_without(got / "report.md", "Wall time"):
        diffs.append("report.md differs (beyond its wall-time table)")
    for p in sorted(ref.glob("*.png")):
        if (got / p.name).exists() and p.read_bytes() != (got / p.name).read_bytes():
            diffs.append(f"{p.name}: bytes differ")
    return diffs


def compare_ablations(ref: Path, got: Path) -> list[str]:
    """A whole ``ablate head`` folder: the same files and no others; the data; each head's training run and its
    evaluation jobs; ablation.json equal but for its timings; ablation.md but for its wall-time line; the figures
    byte for byte."""
    diffs = _file_sets(ref, got)
    diffs += [f"data/{x}" for x in compare_datasets(ref / "data", got / "data")]
    for h in ("flow", "gaussian"):
        if not (got / h).is_dir():
            diffs.append(f"{h}/: missing")
            continue
        diffs += [f"{h}/{x}" for x in compare_runs(ref / h, got / h, (ref, got))]
        try:
            ck = got / h / "checkpoints" / (got / h / "checkpoints" / "latest").read_text().strip()
            diffs += [f"eval/{h}/{x}" for x in compare_jobs(ref / "eval" / h, got / "eval" / h, ck, None)]
        except (OSError, ValueError, KeyError) as e:
            diffs.append(f"eval/{h}: not comparable ({e})")
    ra, rb = _json(ref / "ablation.json"), _json(got / "ablation.json", (ref, got))
    ra.pop("timings", None), rb.pop("timings", None)
    diffs += _json_equal("ablation.json", ra, rb)
    def md(p: Path) -> str:
        return re.sub(r"^Wall time: .*$", "", p.read_text(), flags=re.MULTILINE)
    if (got / "ablation.md").exists() and md(ref / "ablation.md") != md(got / "ablation.md"):
        diffs.append("ablation.md differs (beyond its wall-time line)")
    for f in sorted(p.name for p in ref.glob("*.png")):
        if (got / f).exists() and (ref / f).read_bytes() != (got / f).read_bytes():
            diffs.append(f"{f}: bytes differ")
    return diffs


def compare_conversions(ref: Path, got: Path) -> list[str]:
    """The converted checkpoint ``ck`` and nothing else beside it (no temp folder, no lock): its tensors
    (weights and the authors' unused ones) equal, config.json equal but for the file checksums, metadata.json
    equal."""
    diffs = _file_sets(ref, got)
    a, b = ref / "ck", got / "ck"
    for f in ("model.safetensors", "authors_unused.safetensors"):
        if (a / f).exists() and (b / f).exists():
            diffs += compare_tensors(f, a / f, b / f)
    for f in ("config.json", "metadata.json"):
        if (a / f).exists() and (b / f).exists():
            ja, jb = _json(a / f), _json(b / f)
            ja.pop("checksums", None), jb.pop("checksums", None)
            diffs += _json_equal(f, ja, jb)
    return diffs


def compare_merges(ref: Path, got: Path, src: Path) -> list[str]:
    """The merged folder byte for byte (the same files, nothing left in a temp folder, no lock); no task and no
    temp folder left in the consumed shards."""
    from flowdpt.data.format import find_task_dirs
    diffs = _file_sets(ref, got)
    diffs += [f"{rel}: bytes differ" for rel in sorted(_files(ref) & _files(got))
              if (ref / rel).is_file() and (ref / rel).read_bytes() != (got / rel).read_bytes()]
    left = [str(d.relative_to(src)) for d in find_task_dirs(src)] if src.is_dir() else []
    diffs += [f"task left in a source: {x}" for x in left[:5]]
    diffs += [f"temp folder left in a source: {p.relative_to(src)}" for p in src.rglob("*")
              if p.name.endswith((".merged", ".merging"))] if src.is_dir() else []
    return diffs


def steps_redone(run: Path) -> int:
    """At a kill: the steps a rerun does again, those logged (one metrics.jsonl row per step) past the latest
    checkpoint."""
    from flowdpt.training.checkpoint import resolve_checkpoint
    steps = []
    p = run / "metrics.jsonl"
    for line in (p.read_text().splitlines() if p.exists() else []):
        try:
            steps.append(int(json.loads(line)["step"]))
        except (ValueError, KeyError, TypeError):  # a row torn by the kill
            pass
    try:
        saved = int(resolve_checkpoint(run).name.split("-")[-1])
    except (FlowDPTError, ValueError):  # no checkpoint yet
        saved = 0
    return max(0, max(steps, default=0) - saved)


# ------------------------------------------------------------------------------------------------ main
@dataclass
class Tally:
    kills: int = 0
    rounds: int = 0
    runs: int = 0
    extra_s: float = 0.0
    in_work: int = 0           # kills that landed after the command's first write (the others: in start-up)
    done_before: int = 0       # kills after the work was complete (a rerun refused, as convert does)
    steps_redone: int = 0
    where: Counter = field(default_factory=Counter)
    bad: int = 0
    wall_s: float = 0.0
    problems: list[str] = field(default_factory=list)


def _order(only: list[str], cmds: dict[str, Command]) -> list[str]:
    """``only`` and what it needs, each after what it needs."""
    res: list[str] = []

    def add(n: str) -> None:
        for m in cmds[n].needs:
            add(m)
        if n not in res:
            res.append(n)
    for n in only:
        add(n)
    return res


def run_kills(kills: int, seed: int, out: Path, sizes: Sizes | None = None, only: list[str] | None = None,
              per_round: int = 4, keep: bool = False, progress: bool = True, timeout: float = 600) -> dict[str, Any]:
    """Reference runs, then ``kills`` kills per command in rounds; returns the figures per command."""
    from tqdm.auto import tqdm
    sizes = sizes or Sizes()
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "FLOWDPT_CACHE": str(out / "cache"), "PYTHONPATH": str(REPO)}
    cmds = commands(out, sizes)
    only = list(only or cmds)
    if "merge-xdev" in only and "merge-xdev" not in cmds:
        print("merge-xdev skipped: /dev/shm is not another file system here")
        only.remove("merge-xdev")
    unknown = [n for n in only if n not in cmds]
    if unknown:
        raise SystemExit(f"unknown command(s) {unknown}; expected some of {', '.join(cmds)}")
    (out / "ref").mkdir(exist_ok=True)
    for name in _order(only, cmds):  # a command's inputs are the reference outputs of those it needs
        ref, done = out / "ref" / name, out / "ref" / f"{name}.done"
        if name not in only and done.exists():
            continue
        shutil.rmtree(ref, ignore_errors=True)
        if cmds[name].prepare:
            cmds[name].prepare(ref)
        a = run_attempt(cmds[name], ref, out / f"ref-{name}.log", env, None, timeout)
        if a.rc != 0:
            raise SystemExit(f"the uninterrupted {name} failed (rc {a.rc}); see {out / f'ref-{name}.log'}")
        done.write_text(json.dumps({"wall": a.wall, "first": a.first or 0.0, "marks": a.marks}))
    rng = random.Random(seed)
    tallies = {n: Tally() for n in only}
    bar = tqdm(total=kills * len(only), desc="kills", unit="kill", disable=not progress)
    for name in only:
        cmd, t, ref = cmds[name], tallies[name], out / "ref" / name
        ref_run = json.loads((out / "ref" / f"{name}.done").read_text())
        t0 = time.perf_counter()
        while t.kills < kills:
            t.rounds += 1
            d = out / "rounds" / f"{name}-{t.rounds:03d}"
            shutil.rmtree(d, ignore_errors=True)
            d.parent.mkdir(parents=True, exist_ok=True)
            if cmd.prepare:
                cmd.prepare(d)
            log = out / "rounds" / f"{name}-{t.rounds:03d}.log"
            log.unlink(missing_ok=True)
            wall, finished, round_kills = 0.0, False, 0
            while not finished and round_kills < per_round and t.kills < kills:
                a = run_attempt(cmd, d, log, env, pick_kill(rng, ref_run, cmd, d), timeout)
                wall += a.wall
                t.runs += 1
                if a.killed:
                    t.kills += 1
                    t.in_work += a.first is not None
                    if cmd.where:
                        t.where[cmd.where(d, a.text)] += 1
                    if name in TRAINING:
                        t.steps_redone += steps_redone(d)
                    round_kills += 1
                    bar.update()
                elif a.rc == 0:
                    finished = True
                elif cmd.finished and cmd.finished(a.rc, a.text):
                    t.done_before += 1
                    finished = True
                else:
                    t.problems.append(f"{name} round {t.rounds}: a rerun failed with rc {a.rc} (see {log})")
                    break
            if not finished:
                a = run_attempt(cmd, d, log, env, None, timeout)
                wall, t.runs = wall + a.wall, t.runs + 1
                if a.rc != 0 and cmd.finished and cmd.finished(a.rc, a.text):
                    t.done_before += 1
                elif a.rc != 0:
                    t.problems.append(f"{name} round {t.rounds}: the final rerun failed with rc {a.rc} (see {log})")
                    t.bad += 1
                    continue
            t.extra_s += wall - ref_run["wall"]
            diffs = cmd.compare(ref, d)
            t.bad += len(diffs)
            t.problems += [f"{name} round {t.rounds}: {x}" for x in diffs]
            if not keep and not diffs:
                shutil.rmtree(d, ignore_errors=True)
                if cmd.src:
                    shutil.rmtree(cmd.src(d), ignore_errors=True)
                log.unlink(missing_ok=True)
            t.wall_s = time.perf_counter() - t0
            _figures(tallies, out)  # after every round: an interrupted run still leaves its figures
    bar.close()
    if "merge-xdev" in cmds and not keep:  # the reference's shards on /dev/shm
        shutil.rmtree(cmds["merge-xdev"].src(out / "ref" / "merge-xdev").parent, ignore_errors=True)
    return _figures(tallies, out)


def _figures(tallies: dict[str, Tally], out: Path) -> dict[str, Any]:
    res = {}
    for n, t in tallies.items():
        ref_s = json.loads((out / "ref" / f"{n}.done").read_text())["wall"]
        res[n] = {"kills": t.kills, "kills_in_work": t.in_work, "kills_where": dict(sorted(t.where.items())),
                  "done_before_kill": t.done_before, "rounds": t.rounds, "runs": t.runs,
                  "ref_wall_s": round(ref_s, 2), "work_redone_s": round(t.extra_s, 1),
                  "steps_redone": t.steps_redone if n in TRAINING else None, "wall_s": round(t.wall_s, 1),
                  "lost_or_corrupted": t.bad, "problems": t.problems}
    (out / "kill_results.json").write_text(json.dumps(res, indent=1))
    return res


def print_table(res: dict[str, Any]) -> None:
    print(f"\n{'command':<14} {'kills survived':>14} {'in work':>8} {'rounds':>7} {'runs':>5} {'uninterrupted s':>16} "
          f"{'work redone s':>14} {'steps redone':>13} {'wall s':>7} {'lost/corrupted':>15}")
    for n, r in res.items():
        survived = r["kills"] if r["lost_or_corrupted"] == 0 else 0
        print(f"{n:<14} {survived:>14} {r['kills_in_work']:>8} {r['rounds']:>7} {r['runs']:>5} {r['ref_wall_s']:>16} "
              f"{r['work_redone_s']:>14} {'-' if r['steps_redone'] is None else r['steps_redone']:>13} "
              f"{r['wall_s']:>7} {r['lost_or_corrupted']:>15}")
        if r["kills_where"]:
            print("  kills in: " + ", ".join(f"{k} {v}" for k, v in r["kills_where"].items()))
        if r["done_before_kill"]:
            print(f"  {r['done_before_kill']} kill(s) came after the work was complete (the rerun refused the "
                  f"finished output)")
        for p in r["problems"][:10]:
            print(f"  PROBLEM {p}")
    print("in work: kills after the command's first write (the others hit its start-up); "
          "work redone s: wall time of all runs of a round (killed ones included) minus the uninterrupted run's, "
          "summed over rounds; it includes each rerun's interpreter start-up; steps redone: per kill, the steps logged "
          "past the latest checkpoint, summed; wall s: all of the command's rounds")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--kills", type=int, default=20, help="kills per command")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="/tmp/reliability/kill")
    ap.add_argument("--keep", action="store_true", help="keep every round's output and log")
    ap.add_argument("--commands", default=",".join(NAMES), help=f"some of {','.join(NAMES)}")
    ap.add_argument("--per-round", type=int, default=4, help="kills before a round's run is left to finish")
    ap.add_argument("--steps", type=int, default=Sizes.steps, help="training steps")
    ap.add_argument("--episodes", type=int, default=Sizes.episodes, help="collection episodes per history")
    a = ap.parse_args(argv)
    res = run_kills(a.kills, a.seed, Path(a.out), Sizes(episodes=a.episodes, steps=a.steps),
                    only=[c for c in a.commands.split(",") if c],
                    per_round=a.per_round, keep=a.keep)
    print_table(res)
    return 0 if all(r["lost_or_corrupted"] == 0 and not r["problems"] for r in res.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
