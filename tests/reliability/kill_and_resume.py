#!/usr/bin/env python
"""Kill tests: ``flowdpt collect``, ``flowdpt train --resume`` and ``flowdpt eval`` are killed with SIGKILL
(the whole process group) at seeded random moments and rerun, unchanged, until they finish; the result must
equal an uninterrupted run's: every dataset array, the final checkpoint bit for bit (weights, optimizer,
scheduler, RNG states) on CPU, every evaluation record.

    python tests/reliability/kill_and_resume.py --kills 20 --seed 0 --out /tmp/reliability/kill

Each command runs in rounds: a fresh output directory, up to ``--per-round`` kills, then a run left to finish,
then the comparison. Rounds go on until the command has been killed ``--kills`` times. A fifth of the kills land
anywhere in the start-up (before the uninterrupted run's first write under its output directory), the others
anywhere in the work (timed from the command's first write), so they hit imports, the work, checkpoint saves,
file renames and final writes, however slowly a loaded machine starts Python and torch.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:  # compare with this checkout's readers, whatever flowdpt is installed
    sys.path.insert(0, str(REPO))
TASKS = "point-goal/angle-0[0-4]*,linear-lqr/sys-03[0-3]"  # the smoke recipe's 12 tasks
TRAIN_YAML = """\
model: {n_layers: 1, n_heads: 2, d_model: 32, d_ff: 64, obs_emb: 15, act_emb: 15, rew_emb: 2, context_len: 16}
data: {weights: domain, obs_norm: group}
optim: {lr: 1.0e-3, warmup_ratio: 0.05}
batch_size: 8
steps: STEPS
save_every: SAVE
log_every: 1
keep_checkpoints: 2
threads: 1
device: cpu
"""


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


def commands(base: Path, s: Sizes) -> dict[str, Any]:
    """The three command lines; ``{out}`` is the round's output directory."""
    cfg = base / "train.yaml"
    cfg.write_text(TRAIN_YAML.replace("STEPS", str(s.steps)).replace("SAVE", str(s.save_every)))
    ref = base / "ref"
    return {
        "collect": ["collect", "--tasks", TASKS, "--out", "{out}", "--episodes", str(s.episodes), "--histories",
                    str(s.histories), "--score-episodes", "5", "--workers", "1", "--seed", "0"],
        "train": ["train", "--config", str(cfg), "--data", str(ref / "collect"), "--out", "{out}", "--resume",
                  "--no-progress"],
        "eval": ["eval", str(ref / "train"), "--tasks", "all", "--mode", "online", "--episodes", str(s.eval_episodes),
                 "--seeds", str(s.eval_seeds), "--workers", "1", "--batch-tasks", "1", "--steps", str(s.heun_steps),
                 "--device", "cpu", "--out", "{out}"],
    }


# -------------------------------------------------------------------------------------------- running
def start(argv: list[str], out: Path, log: Path, env: dict[str, str]) -> subprocess.Popen:
    """The real CLI in its own process group (so a kill takes its children too)."""
    args = [a.replace("{out}", str(out)) for a in argv]
    f = open(log, "ab")
    p = subprocess.Popen([sys.executable, "-m", "flowdpt.cli", *args], cwd=REPO, env=env, stdout=f,
                         stderr=subprocess.STDOUT, start_new_session=True)
    f.close()
    return p


def _wrote_since(out: Path, t: float) -> bool:
    """Whether anything under ``out`` was written after time ``t`` (the command has got to its work)."""
    try:
        return any(q.stat().st_mtime > t for q in out.rglob("*"))
    except OSError:  # a file renamed or removed during the scan
        return False


def run_attempt(argv: list[str], out: Path, log: Path, env: dict[str, str], kill: tuple[str, float] | None,
                timeout: float) -> tuple[bool, int, float, float | None]:
    """Run once. ``kill``: ("start", s) SIGKILLs the process group s seconds after the start, ("work", s) s
    seconds after the command first writes under ``out``; None lets it finish. Returns (killed, rc, wall,
    seconds until its first write or None)."""
    t0, w0 = time.perf_counter(), time.time()
    p = start(argv, out, log, env)
    first, deadline = None, (t0 + kill[1]) if kill and kill[0] == "start" else None
    while True:
        rc = p.poll()
        now = time.perf_counter()
        if rc is not None:
            return False, rc, now - t0, first
        if first is None and _wrote_since(out, w0):
            first = now - t0
            if kill and kill[0] == "work":
                deadline = now + kill[1]
        if (deadline is not None and now >= deadline) or now - t0 > timeout:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
            return now - t0 <= timeout, -9 if now - t0 <= timeout else -999, time.perf_counter() - t0, first
        time.sleep(0.05)


# ----------------------------------------------------------------------------------------- comparisons
def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() or (p.is_dir() and not any(p.iterdir()))}


def compare_datasets(ref: Path, got: Path) -> list[str]:
    """Every file present in both and no other; every HDF5 group, array (dtype, shape, values) and attribute
    equal; the metadata JSON equal but for the collection's wall-clock fields."""
    import h5py
    import numpy as np
    diffs = [f"extra file {x}" for x in sorted(_files(got) - _files(ref))]
    diffs += [f"missing file {x}" for x in sorted(_files(ref) - _files(got))]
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


def compare_runs(ref: Path, got: Path) -> list[str]:
    """The final checkpoint: same name, weights bit-identical, training state (optimizer, scheduler, step,
    RNG) identical, config (but out_dir) and metadata equal; the same checkpoints kept, nothing else left."""
    import torch
    from safetensors.torch import load_file
    from flowdpt.training.checkpoint import resolve_checkpoint
    diffs = []
    ka = sorted(p.name for p in (ref / "checkpoints").iterdir())
    kb = sorted(p.name for p in (got / "checkpoints").iterdir())
    if ka != kb:
        diffs.append(f"checkpoints/ holds {kb}, the uninterrupted run {ka}")
    try:
        ca, cb = resolve_checkpoint(ref), resolve_checkpoint(got)
    except Exception as e:
        return diffs + [f"no final checkpoint ({e})"]
    if ca.name != cb.name:
        diffs.append(f"final checkpoint {cb.name}, expected {ca.name}")
    wa, wb = load_file(ca / "model.safetensors"), load_file(cb / "model.safetensors")
    if not _equal(wa, wb):
        diffs.append("model.safetensors: weights differ")
    sa = torch.load(ca / "training_state.pt", weights_only=True)
    sb = torch.load(cb / "training_state.pt", weights_only=True)
    for k in sorted(set(sa) | set(sb)):
        if not _equal(sa.get(k), sb.get(k)):
            diffs.append(f"training_state.pt: {k} differs")
    cfa, cfb = (json.loads((c / "config.json").read_text()) for c in (ca, cb))
    for c in (cfa, cfb):  # the file checksums differ: safetensors writes its header's metadata map in any
        c.pop("out_dir", None)  # order and torch.save a random serialization id; the contents are compared above
        c.pop("checksums", None)
    if cfa != cfb:
        diffs.append("config.json differs")
    if (ca / "metadata.json").read_text() != (cb / "metadata.json").read_text():
        diffs.append("metadata.json differs")
    return diffs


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


COMPARE = {"collect": compare_datasets, "train": compare_runs, "eval": compare_evals}


def steps_logged(run: Path) -> int:
    """Training steps run in all attempts together (metrics.jsonl gets a row per step; a torn row is a kill's)."""
    n = 0
    p = run / "metrics.jsonl"
    for line in (p.read_text().splitlines() if p.exists() else []):
        try:
            json.loads(line)
            n += 1
        except ValueError:
            pass
    return n


# ------------------------------------------------------------------------------------------------ main
@dataclass
class Tally:
    kills: int = 0
    rounds: int = 0
    runs: int = 0
    extra_s: float = 0.0
    steps_redone: int = 0
    in_work: int = 0           # kills that landed after the command's first write (the others: in start-up)
    bad: int = 0
    problems: list[str] = field(default_factory=list)


def run_kills(kills: int, seed: int, out: Path, sizes: Sizes | None = None, only: list[str] | None = None,
              per_round: int = 4, keep: bool = False, progress: bool = True, timeout: float = 600) -> dict[str, Any]:
    """Reference runs, then ``kills`` kills per command in rounds; returns the figures per command."""
    from tqdm.auto import tqdm
    sizes = sizes or Sizes()
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "FLOWDPT_CACHE": str(out / "cache"), "PYTHONPATH": str(REPO)}
    cmds = commands(out, sizes)
    only = only or ["collect", "train", "eval"]
    for name in ("collect", "train", "eval"):  # each later command reads the earlier one's reference output
        ref = out / "ref" / name
        done = out / "ref" / f"{name}.done"
        if name not in only and done.exists():
            continue
        shutil.rmtree(ref, ignore_errors=True)
        _, rc, wall, first = run_attempt(cmds[name], ref, out / f"ref-{name}.log", env, None, timeout)
        if rc != 0:
            raise SystemExit(f"the uninterrupted {name} failed (rc {rc}); see {out / f'ref-{name}.log'}")
        done.write_text(json.dumps([wall, first or 0.0]))
    rng = random.Random(seed)
    tallies = {n: Tally() for n in only}
    bar = tqdm(total=kills * len(only), desc="kills", unit="kill", disable=not progress)
    for name in only:
        t, ref = tallies[name], out / "ref" / name
        ref_s, ref_first = json.loads((out / "ref" / f"{name}.done").read_text())
        while t.kills < kills:
            t.rounds += 1
            d = out / "rounds" / f"{name}-{t.rounds:03d}"
            shutil.rmtree(d, ignore_errors=True)
            d.parent.mkdir(parents=True, exist_ok=True)
            log = out / "rounds" / f"{name}-{t.rounds:03d}.log"
            log.unlink(missing_ok=True)
            wall, finished, round_kills = 0.0, False, 0
            while not finished and round_kills < per_round and t.kills < kills:
                # a fifth of the kills anywhere in the start-up, the others anywhere in the work (timed from the
                # command's first write, so that a loaded machine's slow start-up does not take every kill)
                kill = ("start", rng.uniform(0, ref_first)) if rng.random() < 0.2 else \
                    ("work", rng.uniform(0, ref_s - ref_first))
                killed, rc, w, first = run_attempt(cmds[name], d, log, env, kill, timeout)
                wall += w
                t.runs += 1
                if killed:
                    t.kills += 1
                    t.in_work += first is not None
                    round_kills += 1
                    bar.update()
                elif rc == 0:
                    finished = True
                else:
                    t.problems.append(f"{name} round {t.rounds}: a rerun failed with rc {rc} (see {log})")
                    break
            if not finished:
                _, rc, w, _ = run_attempt(cmds[name], d, log, env, None, timeout)
                wall, t.runs = wall + w, t.runs + 1
                if rc != 0:
                    t.problems.append(f"{name} round {t.rounds}: the final rerun failed with rc {rc} (see {log})")
                    t.bad += 1
                    continue
            t.extra_s += wall - ref_s
            if name == "train":
                t.steps_redone += steps_logged(d) - sizes.steps
            diffs = COMPARE[name](ref, d)
            t.bad += len(diffs)
            t.problems += [f"{name} round {t.rounds}: {x}" for x in diffs]
            if not keep and not diffs:
                shutil.rmtree(d, ignore_errors=True)
                log.unlink(missing_ok=True)
            _figures(tallies, out)  # after every round: an interrupted run still leaves its figures
    bar.close()
    return _figures(tallies, out)


def _figures(tallies: dict[str, Tally], out: Path) -> dict[str, Any]:
    res = {}
    for n, t in tallies.items():
        ref_s = json.loads((out / "ref" / f"{n}.done").read_text())[0]
        res[n] = {"kills": t.kills, "kills_in_work": t.in_work, "rounds": t.rounds, "runs": t.runs,
                  "ref_wall_s": round(ref_s, 2), "work_redone_s": round(t.extra_s, 1),
                  "steps_redone": t.steps_redone if n == "train" else None, "lost_or_corrupted": t.bad,
                  "problems": t.problems}
    (out / "kill_results.json").write_text(json.dumps(res, indent=1))
    return res


def print_table(res: dict[str, Any]) -> None:
    print(f"\n{'command':<9} {'kills survived':>14} {'in work':>8} {'rounds':>7} {'runs':>5} {'uninterrupted s':>16} "
          f"{'work redone s':>14} {'steps redone':>13} {'lost/corrupted':>15}")
    for n, r in res.items():
        survived = r["kills"] if r["lost_or_corrupted"] == 0 else 0
        print(f"{n:<9} {survived:>14} {r['kills_in_work']:>8} {r['rounds']:>7} {r['runs']:>5} {r['ref_wall_s']:>16} "
              f"{r['work_redone_s']:>14} "
              f"{'-' if r['steps_redone'] is None else r['steps_redone']:>13} {r['lost_or_corrupted']:>15}")
        for p in r["problems"][:10]:
            print(f"  PROBLEM {p}")
    print("in work: kills after the command's first write (the others hit its start-up); "
          "work redone s: wall time of all runs of a round (killed ones included) minus the uninterrupted run's, "
          "summed over rounds; it includes each rerun's interpreter start-up")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--kills", type=int, default=20, help="kills per command")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="/tmp/reliability/kill")
    ap.add_argument("--keep", action="store_true", help="keep every round's output and log")
    ap.add_argument("--commands", default="collect,train,eval")
    ap.add_argument("--per-round", type=int, default=4, help="kills before a round's run is left to finish")
    ap.add_argument("--steps", type=int, default=Sizes.steps, help="training steps")
    ap.add_argument("--episodes", type=int, default=Sizes.episodes, help="collection episodes per history")
    a = ap.parse_args(argv)
    res = run_kills(a.kills, a.seed, Path(a.out), Sizes(episodes=a.episodes, steps=a.steps),
                    only=a.commands.split(","), per_round=a.per_round, keep=a.keep)
    print_table(res)
    return 0 if all(r["lost_or_corrupted"] == 0 and not r["problems"] for r in res.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
