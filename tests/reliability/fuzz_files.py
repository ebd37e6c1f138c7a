#!/usr/bin/env python
"""Corrupted-file fuzzing: seeded mutations of a valid dataset and a valid checkpoint, each fed to
``flowdpt data check``, ``flowdpt train`` and ``Agent.load``; every one must fail with one clear line that
names the file (no traceback, no hang, no silent success on bad data).

    python tests/reliability/fuzz_files.py --mutations 200 --seed 0 --out /tmp/reliability/fuzz

The checks run in a long-lived worker process that calls ``flowdpt.cli.main`` (what the ``flowdpt`` console
script runs) and ``Agent.load`` in-process, so each check costs milliseconds instead of a torch import; a
check that takes longer than ``--timeout`` seconds is a hang: the worker is killed and restarted.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import random
import select
import shutil
import subprocess
import sys
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

REPO = Path(__file__).resolve().parents[2]
TASKS = "point-goal/angle-000.0,point-goal/angle-009.0,linear-lqr/sys-030,linear-lqr/sys-031"  # all train split
TRAIN_YAML = """\
model: {n_layers: 1, n_heads: 2, d_model: 32, d_ff: 64, obs_emb: 15, act_emb: 15, rew_emb: 2, context_len: 8}
data: {weights: task, obs_norm: task}
batch_size: 4
steps: STEPS
save_every: 2
log_every: 1
threads: 1
device: cpu
"""


# ------------------------------------------------------------------------------------------- worker side
def _worker() -> None:
    """Serve one check per stdin line; reply one JSON line: rc, out (stdout + stderr), traceback."""
    sys.path.insert(0, str(REPO))
    from flowdpt.cli import main
    from flowdpt.errors import FlowDPTError
    real_out = sys.stdout
    for line in sys.stdin:
        req = json.loads(line)
        buf_out, buf_err, tb, rc = io.StringIO(), io.StringIO(), None, 0
        with contextlib.redirect_stdout(buf_out), contextlib.redirect_stderr(buf_err):
            try:
                if "argv" in req:
                    rc = main(req["argv"])
                else:
                    from flowdpt.inference import Agent
                    try:
                        Agent.load(req["agent_load"], device="cpu")
                    except FlowDPTError as e:  # what a caller of the API sees: one line
                        print(f"flowdpt: error: {e}", file=sys.stderr)
                        rc = 2
            except SystemExit as e:
                rc = e.code if isinstance(e.code, int) else 1
            except BaseException:  # anything else would reach the user as a raw traceback
                tb = traceback.format_exc()
                rc = 1
        real_out.write(json.dumps({"rc": rc, "out": buf_out.getvalue(), "err": buf_err.getvalue(),
                                   "traceback": tb}) + "\n")
        real_out.flush()


class Worker:
    """The driver's handle on the worker process (restarted after a hang)."""

    def __init__(self, env: dict[str, str]):
        self.env, self.p = env, None

    def _start(self) -> None:
        self.p = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--worker"], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, text=True, env=self.env, start_new_session=True)

    def ask(self, req: dict[str, Any], timeout: float) -> dict[str, Any]:
        if self.p is None or self.p.poll() is not None:
            self._start()
        self.p.stdin.write(json.dumps(req) + "\n")
        self.p.stdin.flush()
        ready, _, _ = select.select([self.p.stdout], [], [], timeout)
        line = self.p.stdout.readline() if ready else ""
        if not line:  # a hang (or the worker died): kill it, report, start afresh next time
            self.close()
            return {"rc": None, "out": "", "err": "", "traceback": None, "hang": True}
        return json.loads(line)

    def close(self) -> None:
        if self.p is not None:
            if self.p.poll() is None:
                os.killpg(self.p.pid, 9)
            self.p.wait()
            self.p = None


# ------------------------------------------------------------------------------------------ base inputs
def build_base(base: Path, env: dict[str, str], steps: int = 4) -> dict[str, Path]:
    """A valid dataset (4 tasks, 2 histories each) and a valid run directory with two checkpoints."""
    data, run = base / "data", base / "run"
    py = [sys.executable, "-m", "flowdpt.cli"]
    if not (data / "point-goal").exists():
        subprocess.run(py + ["collect", "--tasks", TASKS, "--out", str(data), "--episodes", "6", "--histories", "2",
                             "--score-episodes", "2", "--workers", "1"], check=True, env=env, cwd=REPO,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    cfg = base / "train.yaml"
    cfg.write_text(TRAIN_YAML.replace("STEPS", str(steps)))
    if not (run / "checkpoints" / "latest").exists():
        subprocess.run(py + ["train", "--config", str(cfg), "--data", str(data), "--out", str(run), "--no-progress"],
                       check=True, env=env, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ck = run / "checkpoints" / (run / "checkpoints" / "latest").read_text().strip()
    return {"data": data, "run": run, "ck": ck, "cfg": cfg}


# ---------------------------------------------------------------------------------------------- mutations
@dataclass
class Mutation:
    """One corruption: ``kind`` applied to ``target`` (a path relative to the dataset or run copy)."""

    kind: str
    side: str                  # data | ckpt
    target: str
    params: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        p = ",".join(f"{k}={v}" for k, v in self.params.items() if k != "seed")
        return f"{self.kind}({self.target}{'; ' + p if p else ''})"


def _flip_bits(path: Path, rng: random.Random, n: int) -> None:
    b = bytearray(path.read_bytes())
    for _ in range(n):
        i = rng.randrange(len(b))
        b[i] ^= 1 << rng.randrange(8)
    path.write_bytes(bytes(b))


def _strip_sha(task_dir: Path, fname: str) -> None:
    """Semantic h5 mutations model a file whose writer got it wrong (or the authors' release, which has no
    checksums): the checksum must not be what catches them."""
    meta_p = task_dir / f"{task_dir.name}.json"
    meta = json.loads(meta_p.read_text())
    for info in (meta.get("files") or {}).values():
        info.pop("sha256", None)
    meta_p.write_text(json.dumps(meta))


def _resign_ck(ck: Path) -> None:
    """Record the checksums of the checkpoint's files as they are now, so that what catches a mutation is the
    check of that content (a file's checksum has tests of its own)."""
    from flowdpt.training.checkpoint import write_config
    write_config(ck, json.loads((ck / "config.json").read_text()))


def _h5_edit(path: Path, rng: random.Random, what: str) -> str:
    import h5py
    import numpy as np
    with h5py.File(path, "r+") as f:
        g = rng.choice(sorted(f.keys()))
        grp = f[g]
        key = rng.choice(sorted(grp.keys()))
        if what == "delete-key":
            del grp[key]
            return f"{g}/{key}"
        if what == "rename-key":
            grp.move(key, key + "_renamed")
            return f"{g}/{key}"
        if what == "rename-group":
            start = int(g.split("-")[0])
            f.move(g, rng.choice([f"{start + 1}-{int(g.split('-')[1]) + 1}", "group", f"{g}-x"]))
            return g
        if what == "wrong-dtype":
            v = grp[key][()]
            del grp[key]
            dt = rng.choice(["S8", "complex64"])
            grp.create_dataset(key, data=v.astype(dt) if dt != "S8" else np.full(v.shape, b"x", dtype="S8"))
            return f"{g}/{key}->{dt}"
        if what == "wrong-shape":
            v = grp[key][()]
            del grp[key]
            how = rng.choice(["rows-1", "width+1", "3d"])
            if how == "rows-1":
                v = v[:-1]
            elif how == "width+1":
                v = np.concatenate([v.reshape(len(v), -1), np.zeros((len(v), 1), v.dtype)], 1)
            else:
                v = v.reshape(len(v), -1)[:, :, None]
            grp.create_dataset(key, data=v)
            return f"{g}/{key}:{how}"
        if what == "nonfinite":
            key = rng.choice(["reward", "proprio_observation", "action", "demonstrator_action"])
            v = grp[key][()]
            flat = v.reshape(-1)
            flat[rng.randrange(len(flat))] = rng.choice([np.nan, np.inf, -np.inf])
            grp[key][...] = flat.reshape(v.shape)
            return f"{g}/{key}"
        if what == "bad-step-neg":  # a negative step inside an episode (not at its start)
            s = grp["step_num"][()]
            s[rng.randrange(1, len(s))] = -1
            grp["step_num"][...] = s
            return f"{g}/step_num"
        if what == "h5-external":  # an array that is a link to another local file
            secret = path.parents[2].parent / "secret.h5"  # beside the dataset (family/task/file.h5), not in it
            with h5py.File(secret, "w") as sf:
                sf["data"] = grp["reward"][()]
            del grp["reward"]
            grp["reward"] = h5py.ExternalLink(str(secret), "/data")
            return f"{g}/reward"
        if what == "bad-step0":
            g0 = sorted(f.keys(), key=lambda s: int(s.split("-")[0]))[0]
            s = f[g0]["step_num"][()]
            s[0] = 3
            f[g0]["step_num"][...] = s
            return g0
    raise ValueError(what)


META_TYPE_FAULTS: list[tuple[str, Any]] = [
    ("task_name", 123), ("task_name", ["a"]), ("group_name", 7), ("group_name", {"x": 1}), ("split", 3),
    ("obs_mean", "abc"), ("obs_std", "abc"), ("obs_std", [1.0]), ("obs_mean", {"a": 1}), ("obs_std", [float("nan")] * 2),
    ("obs_std", [-1.0, -1.0]), ("reward_scale", "big"), ("reward_scale", [1]), ("episode_sparsity", "x"),
    ("observation_shape", "x"), ("observation_shape", {"proprio": "x"}), ("action_dim", "2"), ("action_dim", 99),
    ("files", [1, 2]), ("domain", 5),
]
META_VALUE_FAULTS: list[tuple[str, Any]] = [  # right type, wrong value ("=demo": the demonstrator's score)
    ("random_score", "=demo"), ("random_score", float("nan")), ("demonstrator_score", float("inf")),
    ("split", "validation"), ("reward_scale", 0), ("episode_sparsity", -1.0), ("transitions", -3),
    ("obs_mean", [float("inf"), 0.0]), ("params", {"x": [float("nan")]}), ("complete", "yes"),
    ("episode_length", 0), ("random_success", 2.0),
]
CONFIG_FAULTS: list[tuple[tuple[str, ...], Any]] = [
    (("model",), None), (("model",), "x"), (("model", "d_model"), "x"), (("model", "d_model"), 48),
    (("model", "n_layers"), 3), (("model", "groups"), "x"), (("model", "groups"), {}), (("model", "context_len"), -1),
    (("model", "head"), 5), (("model", "bogus_field"), 1), (("model", "n_heads"), 0),
]
CK_META_FAULTS: list[tuple[str, Any]] = [
    ("group_name", "no-such-group"), ("group_name", 5), ("obs_mean", None), ("obs_std", "x"), ("obs_std", [1.0]),
    ("obs_mean", [float("nan"), 0.0]), ("observation_shape", None), ("action_dim", "1"), ("reward_scale", "x"),
]


def _set_path(d: dict, keys: tuple[str, ...], value: Any) -> None:
    for k in keys[:-1]:
        d = d[k]
    if value is None:
        d.pop(keys[-1], None)
    else:
        d[keys[-1]] = value


def make_mutations(n: int, seed: int, base: dict[str, Path]) -> list[Mutation]:
    """``n`` seeded mutations spread over every kind the issue names, for the dataset and the checkpoint."""
    rng = random.Random(seed)
    data = base["data"]
    h5s = sorted(str(p.relative_to(data)) for p in data.rglob("*.h5"))
    jsons = sorted(str(p.relative_to(data)) for p in data.rglob("*.json") if p.stem == p.parent.name)
    ck_bin, ck_json = ["model.safetensors", "training_state.pt"], ["config.json", "metadata.json"]
    kinds: list[tuple[str, Callable[[], Mutation]]] = [
        ("truncate", lambda: Mutation("truncate", "data", rng.choice(h5s + jsons), {"frac": round(rng.random() * 0.95, 3)})),
        ("truncate", lambda: Mutation("truncate", "ckpt", rng.choice(ck_bin + ck_json), {"frac": round(rng.random() * 0.95, 3)})),
        ("bitflip", lambda: Mutation("bitflip", "data", rng.choice(h5s), {"bits": rng.randint(1, 8), "seed": rng.random()})),
        ("bitflip", lambda: Mutation("bitflip", "ckpt", rng.choice(ck_bin), {"bits": rng.randint(1, 8), "seed": rng.random()})),
        ("empty", lambda: Mutation("empty", "data", rng.choice(h5s + jsons))),
        ("empty", lambda: Mutation("empty", "ckpt", rng.choice(ck_bin + ck_json))),
        ("dir", lambda: Mutation("dir", "data", rng.choice(h5s + jsons))),
        ("dir", lambda: Mutation("dir", "ckpt", rng.choice(ck_bin + ck_json))),
        ("delete-file", lambda: Mutation("delete-file", "data", rng.choice(h5s + jsons))),
        ("rename-file", lambda: Mutation("rename-file", "data", rng.choice(h5s + jsons))),
        ("delete-file", lambda: Mutation("delete-file", "ckpt", rng.choice(ck_bin + ck_json))),
        *[(w, (lambda w=w: Mutation(w, "data", rng.choice(h5s), {"seed": rng.random()})))
          for w in ("delete-key", "rename-key", "rename-group", "wrong-dtype", "wrong-shape", "nonfinite", "nonfinite",
                    "bad-step0", "bad-step-neg", "h5-external")],
        ("meta-value", lambda: Mutation("meta-value", "data", rng.choice(jsons), {"fault": rng.randrange(len(META_VALUE_FAULTS))})),
        ("files-lacks", lambda: Mutation("files-lacks", "data", rng.choice(jsons))),
        ("meta-missing", lambda: Mutation("meta-missing", "data", rng.choice(jsons), {"field": "task_name"})),
        ("meta-type", lambda: Mutation("meta-type", "data", rng.choice(jsons), {"fault": rng.randrange(len(META_TYPE_FAULTS))})),
        ("meta-type", lambda: Mutation("meta-type", "data", rng.choice(jsons), {"fault": rng.randrange(len(META_TYPE_FAULTS))})),
        ("group-dims", lambda: Mutation("group-dims", "data", rng.choice([j for j in jsons if "linear-lqr" in j]))),
        ("config-field", lambda: Mutation("config-field", "ckpt", "config.json", {"fault": rng.randrange(len(CONFIG_FAULTS))})),
        ("ck-meta-field", lambda: Mutation("ck-meta-field", "ckpt", "metadata.json", {"fault": rng.randrange(len(CK_META_FAULTS))})),
        *[(w, (lambda w=w: Mutation(w, "ckpt", "model.safetensors", {"seed": rng.random()})))
          for w in ("st-delete-key", "st-rename-key", "st-dtype", "st-shape", "st-nonfinite")],
        *[(w, (lambda w=w: Mutation(w, "ckpt", "training_state.pt", {"seed": rng.random()})))
          for w in ("state-missing-key", "state-wrong-type", "state-opt-shape")],
    ]
    seen: set[str] = set()
    first = [k for k in kinds if not (k[0] in seen or seen.add(k[0]))]  # one of each kind, then the others
    kinds = first + [k for k in kinds if k not in first]
    return [kinds[i][1]() if i < len(kinds) else rng.choice(kinds)[1]() for i in range(n)]


def apply(m: Mutation, root: Path) -> str:
    """Apply ``m`` to the copy under ``root``; returns a detail string for the table."""
    rng = random.Random(m.params.get("seed", 0))
    p = root / m.target
    if m.kind == "truncate":
        b = p.read_bytes()
        p.write_bytes(b[:int(len(b) * m.params["frac"])])
    elif m.kind == "bitflip":
        _flip_bits(p, rng, m.params["bits"])
    elif m.kind == "empty":
        p.write_bytes(b"")
    elif m.kind == "dir":
        p.unlink()
        p.mkdir()
    elif m.kind == "delete-file":
        p.unlink()
    elif m.kind == "rename-file":
        p.rename(p.with_name(p.name + ".bak"))
    elif m.kind in ("delete-key", "rename-key", "rename-group", "wrong-dtype", "wrong-shape", "nonfinite", "bad-step0",
                    "bad-step-neg", "h5-external"):
        _strip_sha(p.parent, p.name)
        return _h5_edit(p, rng, m.kind)
    elif m.kind == "meta-missing":
        meta = json.loads(p.read_text())
        meta.pop(m.params["field"])
        p.write_text(json.dumps(meta))
    elif m.kind == "meta-type":
        k, v = META_TYPE_FAULTS[m.params["fault"]]
        meta = json.loads(p.read_text())
        meta[k] = v
        p.write_text(json.dumps(meta))
        return f"{k}={v!r}"
    elif m.kind == "meta-value":
        k, v = META_VALUE_FAULTS[m.params["fault"]]
        meta = json.loads(p.read_text())
        meta[k] = meta["demonstrator_score"] if v == "=demo" else v
        p.write_text(json.dumps(meta))
        return f"{k}={v!r}"
    elif m.kind == "files-lacks":  # the files map no longer lists a history that is on disk
        meta = json.loads(p.read_text())
        meta["files"].pop(sorted(meta["files"])[0])
        p.write_text(json.dumps(meta))
    elif m.kind == "group-dims":  # an LQR task (2 obs, 1 action) claims a point-goal group (2 obs, 2 actions)
        meta = json.loads(p.read_text())
        other = next(q for q in root.rglob("*.json") if q.stem == q.parent.name and "point-goal" in str(q))
        meta["group_name"] = json.loads(other.read_text())["group_name"]
        p.write_text(json.dumps(meta))
    elif m.kind == "config-field":
        keys, v = CONFIG_FAULTS[m.params["fault"]]
        c = json.loads(p.read_text())
        _set_path(c, keys, v)
        p.write_text(json.dumps(c))
        _resign_ck(root)
        return f"{'.'.join(keys)}={v!r}"
    elif m.kind == "ck-meta-field":
        k, v = CK_META_FAULTS[m.params["fault"]]
        meta = json.loads(p.read_text())
        task = sorted(meta)[int(m.params.get("seed", 0) * len(meta))] if meta else None
        _set_path(meta[task], (k,), v)
        p.write_text(json.dumps(meta))
        _resign_ck(root)
        return f"{task}.{k}={v!r}"
    elif m.kind.startswith("st-"):
        import torch
        from safetensors.torch import load_file, save_file
        sd = load_file(p)
        key = rng.choice(sorted(sd))
        if m.kind == "st-delete-key":
            del sd[key]
        elif m.kind == "st-rename-key":
            sd[key + ".renamed"] = sd.pop(key)
        elif m.kind == "st-dtype":
            sd[key] = sd[key].to(rng.choice([torch.float16, torch.int32, torch.float64]))
        elif m.kind == "st-shape":
            sd[key] = torch.cat([sd[key].reshape(-1), torch.zeros(1)])
        else:
            t = sd[key].clone().reshape(-1)
            t[rng.randrange(t.numel())] = rng.choice([float("nan"), float("inf")])
            sd[key] = t.reshape(sd[key].shape)
        save_file(sd, p, metadata={"format": "flowdpt", "model_type": "FMDPT"})
        _resign_ck(root)
        return key
    elif m.kind.startswith("state-"):
        import torch
        st = torch.load(p, weights_only=True)
        if m.kind == "state-missing-key":
            k = rng.choice(["optimizer", "scheduler", "step", "rng"])
            del st[k]
        elif m.kind == "state-wrong-type":
            k = rng.choice(["step", "rng", "scheduler"])
            st[k] = "x" if k != "step" else "seven"
        else:
            states = st["optimizer"]["state"]
            k = rng.choice(sorted(states))
            states[k]["exp_avg"] = torch.zeros(3, 3, 3)
        torch.save(st, p)
        _resign_ck(root)
        return k
    else:
        raise ValueError(m.kind)
    return ""


# ------------------------------------------------------------------------------------------------ checks
def judge(res: dict[str, Any], names: list[str]) -> str:
    """'caught' or why it escaped: hang, traceback, silent success, exit 0, no clean line naming the file."""
    if res.get("hang"):
        return "hang"
    if res["traceback"]:
        return "traceback"
    text = res["out"] + res["err"]
    if "Traceback" in text:
        return "traceback"
    if res["rc"] == 0:
        return "silent success"
    lines = [x for x in res["err"].splitlines() if x.startswith(("flowdpt: error:", "error:"))]
    if not lines:
        return "no error line"
    if not any(n in x for x in lines for n in names):
        return "file not named"
    return "caught"


def checks_for(m: Mutation, copy_root: Path, base: dict[str, Path]) -> list[tuple[str, dict[str, Any]]]:
    """The checks a mutation must fail: the dataset side goes through `data check` and `train`; the checkpoint
    side through `train --resume` (weights + training state) and `Agent.load` (weights + config + metadata)."""
    cfg = str(base["cfg"])
    if m.side == "data":
        run = copy_root.parent / "run-on-bad-data"
        return [("data check", {"argv": ["data", "check", str(copy_root)]}),
                ("train", {"argv": ["train", "--config", cfg, "--data", str(copy_root), "--out", str(run),
                                    "--steps", "1", "--no-progress"]})]
    run = copy_root.parent.parent  # copy_root is run/checkpoints/step-N
    out: list[tuple[str, dict[str, Any]]] = []
    if m.target == "training_state.pt" or (m.target == "model.safetensors" and m.kind != "delete-file"):
        # (without its weights the checkpoint is incomplete: --resume then takes the previous one, by design)
        out.append(("train --resume", {"argv": ["train", "--config", cfg, "--data", str(base["data"]), "--out",
                                                str(run), "--resume", "--no-progress"]}))
    if m.target != "training_state.pt":  # Agent.load never reads the training state
        out.append(("Agent.load", {"agent_load": str(copy_root)}))
    return out


def run_fuzz(n: int, seed: int, out: Path, timeout: float = 120.0, progress: bool = True,
             keep: bool = False) -> dict[str, Any]:
    """Build the base inputs, apply ``n`` mutations one at a time to fresh copies and judge every check."""
    from tqdm.auto import tqdm
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "FLOWDPT_CACHE": str(out / "cache"), "PYTHONPATH": str(REPO)}
    base = build_base(out / "base", env)
    muts = make_mutations(n, seed, base)
    worker = Worker(env)
    rows, per_kind = [], {}
    try:
        for i, m in enumerate(tqdm(muts, desc="fuzz", unit="mutation", disable=not progress, mininterval=2)):
            case = out / "cases" / f"{i:04d}"
            shutil.rmtree(case, ignore_errors=True)
            if m.side == "data":
                root = case / "data"
                shutil.copytree(base["data"], root)
            else:
                shutil.copytree(base["run"], case / "run", ignore=shutil.ignore_patterns("metrics.jsonl", "*.lock"))
                root = case / "run" / "checkpoints" / base["ck"].name
            detail = apply(m, root)
            names = [m.target.split("/")[-1], str(Path(m.target).parent.name) if "/" in m.target else root.name]
            verdicts, messages = {}, {}
            todo = checks_for(m, root, base)
            assert todo, f"mutation {m.label} has no check that must fail"
            for what, req in todo:
                res = worker.ask(req, timeout)
                verdicts[what] = judge(res, names)
                err = [x for x in res["err"].splitlines() if x.startswith(("flowdpt: error:", "error:"))]
                messages[what] = err[0][:300] if err else ""
                if verdicts[what] != "caught":
                    msg = (res.get("traceback") or res["err"] or res["out"]).strip().splitlines()
                    verdicts[what] += f": {msg[-1][:160] if msg else ''}"
            ok = all(v == "caught" for v in verdicts.values())
            rows.append({"i": i, "mutation": m.label, "detail": detail, "verdicts": verdicts, "messages": messages, "ok": ok})
            k = per_kind.setdefault(m.kind, {"tried": 0, "caught": 0, "escaped": 0})
            k["tried"] += 1
            k["caught" if ok else "escaped"] += 1
            if not keep:
                shutil.rmtree(case, ignore_errors=True)
    finally:
        worker.close()
    if not keep:
        shutil.rmtree(out / "cases", ignore_errors=True)
    checks = sum(len(r["verdicts"]) for r in rows)
    summary = {"mutations": len(rows), "caught": sum(r["ok"] for r in rows), "escaped": sum(not r["ok"] for r in rows),
               "checks": checks, "per_kind": per_kind, "escapes": [r for r in rows if not r["ok"]]}
    (out / "fuzz_results.json").write_text(json.dumps({"summary": summary, "rows": rows}, indent=1))
    return summary


def print_table(s: dict[str, Any]) -> None:
    print(f"\n{'mutation kind':<20} {'tried':>6} {'caught':>7} {'escaped':>8}")
    for k, v in sorted(s["per_kind"].items()):
        print(f"{k:<20} {v['tried']:>6} {v['caught']:>7} {v['escaped']:>8}")
    print(f"{'TOTAL':<20} {s['mutations']:>6} {s['caught']:>7} {s['escaped']:>8}   ({s['checks']} checks run)")
    for r in s["escapes"][:40]:
        print(f"ESCAPE #{r['i']} {r['mutation']} [{r['detail']}]: {r['verdicts']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mutations", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="/tmp/reliability/fuzz")
    ap.add_argument("--keep", action="store_true", help="keep every mutated copy under OUT/cases")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds after which a check counts as a hang")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        _worker()
        return 0
    s = run_fuzz(a.mutations, a.seed, Path(a.out), a.timeout, keep=a.keep)
    print_table(s)
    return 0 if s["escaped"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
