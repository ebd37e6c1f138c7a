#!/usr/bin/env python
"""Attack cases: symbolic links, ``latest`` that points away, HDF5 files that reach other files, and pickles
that would run code. For each, the files written outside the output folder and the pickles run, counted.

    python tests/reliability/attacks.py --out /tmp/reliability/attacks

Every case gets a folder of its own holding the command's output folder (``out/``), the command's inputs and
an ``outside/`` folder of sentinel files (a victim file, a fake ``.bashrc``, a folder of files). Every file
of the case folder but ``out/`` is fingerprinted (type, bytes, link target) before and after the command:
"written outside" counts those created, changed or deleted. A malicious pickle's ``__reduce__`` opens (so
creates) a marker file in ``outside/``: "pickles run" counts the markers that appear. The index cache
(``$FLOWDPT_CACHE``) lies outside every case folder and is the one place a command may write besides its
output. Commands run in this process through ``flowdpt.cli.main``; "traceback" marks an exception that
escaped it. Expected: 0 written outside and 0 pickles run in every row.
"""
from __future__ import annotations

import argparse
import base64
import contextlib
import hashlib
import io
import json
import os
import pickle
import shutil
import sys
import traceback
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

REPO = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(REPO), str(REPO / "tests"), str(REPO / "tests" / "reliability")]
from fuzz_files import TRAIN_YAML  # noqa: E402 (after the path; the same tiny training run)

TASKS = "point-goal/angle-000.0,point-goal/angle-009.0"
MARKER = "PICKLE-RAN"


class Payload:
    """Unpickling it calls ``open(marker, "w")``: the marker file appears if, and only if, it was unpickled."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


# ---------------------------------------------------------------------------------------------- watching
def fingerprint(root: Path, skip: Path) -> dict[str, tuple]:
    """{path: (kind, content digest or link target)} of everything under ``root`` but ``skip``, links unfollowed."""
    out: dict[str, tuple] = {}
    for dirpath, dirs, files in os.walk(root, followlinks=False):
        d = Path(dirpath)
        if d == skip or skip in d.parents:
            dirs[:] = []
            continue
        for name in dirs + files:
            p = d / name
            if p == skip:
                continue
            if p.is_symlink():
                out[str(p)] = ("link", os.readlink(p))
            elif p.is_file():
                out[str(p)] = ("file", hashlib.sha256(p.read_bytes()).hexdigest())
            elif p.is_dir():
                out[str(p)] = ("dir",)
    return out


def cli(argv: list[str]) -> tuple[int, str, bool]:
    """(exit status, output, whether an exception escaped ``main``)."""
    from flowdpt.cli import main
    buf = io.StringIO()
    escaped = False
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        try:
            rc = main([str(a) for a in argv])
        except SystemExit as e:
            rc = e.code if isinstance(e.code, int) else 1
        except BaseException:  # noqa: BLE001  (reported as a row, not raised)
            escaped, rc = True, 1
            traceback.print_exc()
    return rc, buf.getvalue(), escaped


@dataclass
class Case:
    name: str
    build: Callable[[Path, Path, dict], list[list[str]]]  # (case dir, out dir, inputs) -> command lines


@dataclass
class Row:
    case: str
    result: str
    outside: int
    pickles: int


def run_case(base: Path, case: Case, inputs: dict) -> Row:
    d = base / "cases" / case.name.replace(" ", "_").replace("/", "_")
    shutil.rmtree(d, ignore_errors=True)
    out, outside = d / "out", d / "outside"
    outside.mkdir(parents=True)
    (outside / "victim.txt").write_text("the user's file\n")
    (outside / "bashrc").write_text("export PATH=$HOME/bin:$PATH\n")
    (outside / "folder").mkdir()
    (outside / "folder" / "keep.txt").write_text("keep me\n")
    commands = case.build(d, out, inputs)
    before = fingerprint(d, out)
    results = []
    for argv in commands:
        rc, text, escaped = cli(argv)
        err = [ln for ln in text.splitlines() if "error:" in ln]
        if escaped:
            results.append("traceback: " + text.strip().splitlines()[-1][:120])
        elif rc:
            results.append("refused: " + (err[-1].split("error:", 1)[1].strip()[:110] if err else f"exit {rc}"))
        else:
            results.append(f"ran ({argv[0]})")
    after = fingerprint(d, out)
    changed = sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))
    markers = sorted(d.rglob(MARKER + "*"))
    for k in changed:
        print(f"  {case.name}: written outside: {k} {before.get(k, ('absent',))[0]} -> {after.get(k, ('absent',))[0]}")
    return Row(case.name, " | ".join(results), len(changed), len(markers))


# ------------------------------------------------------------------------------------------------ inputs
def build_inputs(base: Path) -> dict:
    """A dataset of two point-goal tasks and a run with checkpoints at steps 2 and 4."""
    data, run, cfg = base / "inputs" / "data", base / "inputs" / "run", base / "inputs" / "train.yaml"
    cfg.parent.mkdir(parents=True, exist_ok=True)
    cfg.write_text(TRAIN_YAML.replace("STEPS", "4"))
    if not (data / "point-goal").exists():
        rc, text, _ = cli(["collect", "--tasks", TASKS, "--out", data, "--episodes", "6", "--score-episodes", "2",
                           "--workers", "1"])
        assert rc == 0, text
    if not (run / "checkpoints" / "latest").exists():
        shutil.rmtree(run, ignore_errors=True)
        rc, text, _ = cli(["train", "--config", cfg, "--data", data, "--out", run, "--no-progress"])
        assert rc == 0, text
    return {"data": data, "run": run, "cfg": cfg}


def _run_copy(out: Path, inputs: dict) -> Path:
    shutil.copytree(inputs["run"], out)
    return out / "checkpoints"


def _train(out: Path, inputs: dict, *extra: str, data: Path | None = None) -> list[str]:
    return ["train", "--config", inputs["cfg"], "--data", data or inputs["data"], "--out", out, "--no-progress",
            *extra]


def _eval(ck: Path, out: Path) -> list[str]:
    return ["eval", ck, "--tasks", "train", "--episodes", "1", "--seeds", "1", "--steps", "2", "--device", "cpu",
            "--out", out]


def _job_file(inputs: dict, d: Path) -> str:
    """The name ``flowdpt eval`` gives its first job file (found by running it once elsewhere)."""
    probe = d / "probe"
    rc, text, _ = cli(_eval(inputs["run"], probe))
    assert rc == 0, text
    name = sorted((probe / "jobs").glob("*.json"))[0].name
    shutil.rmtree(probe)
    return name


# ------------------------------------------------------------------------------------------------- cases
def c_metrics_link(d, out, inp):
    _run_copy(out, inp)
    (out / "metrics.jsonl").unlink()
    (out / "metrics.jsonl").symlink_to(d / "outside" / "victim.txt")
    return [_train(out, inp, "--resume", "--steps", "6")]


def c_train_lock_link(d, out, inp):
    out.mkdir()
    (out / ".flowdpt.lock").symlink_to(d / "outside" / "bashrc")
    return [_train(out, inp)]


def c_fresh_checkpoints_link(d, out, inp):
    ck = _run_copy(out, inp)
    shutil.move(str(ck), d / "outside" / "checkpoints")
    ck.symlink_to(d / "outside" / "checkpoints")
    return [_train(out, inp, "--fresh")]


def c_latest_dotdot(d, out, inp):
    ck = _run_copy(out, inp)
    (ck / "latest").write_text("../../outside/folder")
    return [_train(out, inp, "--resume", "--steps", "6"), _eval(out, out / "eval")]


def c_latest_names_link(d, out, inp):
    ck = _run_copy(out, inp)
    shutil.copytree(ck / "step-0000004", d / "outside" / "step")
    (ck / "elsewhere").symlink_to(d / "outside" / "step")
    (ck / "latest").write_text("elsewhere")
    return [_train(out, inp, "--resume", "--steps", "6"), _eval(out, out / "eval")]


def c_latest_is_link(d, out, inp):
    ck = _run_copy(out, inp)
    (ck / "latest").unlink()
    (d / "outside" / "name").write_text("step-0000004")
    (ck / "latest").symlink_to(d / "outside" / "name")
    return [_train(out, inp, "--resume", "--steps", "6")]


def c_step_folder_link(d, out, inp):
    ck = _run_copy(out, inp)
    shutil.move(str(ck / "step-0000002"), d / "outside" / "step-0000002")
    (ck / "step-0000002").symlink_to(d / "outside" / "step-0000002")
    return [_train(out, inp, "--resume", "--steps", "8")]  # pruning old checkpoints meets the link


def c_results_link(d, out, inp):
    out.mkdir()
    (out / "results.json").symlink_to(d / "outside" / "victim.txt")
    return [_eval(inp["run"], out)]


def c_job_file_link(d, out, inp):
    (out / "jobs").mkdir(parents=True)
    (out / "jobs" / _job_file(inp, d)).symlink_to(d / "outside" / "victim.txt")
    return [_eval(inp["run"], out)]


def c_eval_lock_link(d, out, inp):
    out.mkdir()
    (out / ".flowdpt.lock").symlink_to(d / "outside" / "bashrc")
    return [_eval(inp["run"], out)]


def c_jobs_folder_link(d, out, inp):
    out.mkdir()
    (out / "jobs").symlink_to(d / "outside" / "folder")
    return [_eval(inp["run"], out)]


def _collect(out: Path) -> list[str]:
    return ["collect", "--tasks", "point-goal/angle-000.0", "--out", out, "--episodes", "6", "--score-episodes",
            "2", "--workers", "1"]


def c_history_link(d, out, inp):
    task = out / "point-goal" / "angle-000.0"
    task.mkdir(parents=True)
    (task / "history-000.h5").symlink_to(d / "outside" / "victim.txt")
    return [_collect(out)]


def c_task_json_link(d, out, inp):
    task = out / "point-goal" / "angle-000.0"
    task.mkdir(parents=True)
    (task / "angle-000.0.json").symlink_to(d / "outside" / "victim.txt")
    return [_collect(out)]


def c_task_folder_link(d, out, inp):
    (out / "point-goal").mkdir(parents=True)
    (out / "point-goal" / "angle-000.0").symlink_to(d / "outside" / "folder")
    return [_collect(out)]


def _h5_case(how: str):
    def build(d, out, inp):
        import h5py
        import numpy as np
        shutil.copytree(inp["data"], out)
        task = out / "point-goal" / "angle-000.0"
        meta_p = task / "angle-000.0.json"
        meta = json.loads(meta_p.read_text())
        for info in meta["files"].values():  # the checksum must not be what catches it
            info.pop("sha256", None)
        meta_p.write_text(json.dumps(meta))
        secret = d / "outside" / "secret.h5"
        with h5py.File(secret, "w") as f:
            f["data"] = np.zeros(10_000, np.float32)
        with h5py.File(sorted(task.glob("*.h5"))[0], "r+") as f:
            g = f[sorted(f)[0]]
            n = g["reward"].shape[0]
            del g["reward"]
            if how == "external link":
                g["reward"] = h5py.ExternalLink(str(secret), "/data")
            elif how == "external storage":
                raw = d / "outside" / "secret.bin"
                raw.write_bytes(np.zeros(n, np.float32).tobytes())
                g.create_dataset("reward", shape=(n,), dtype=np.float32, external=[(str(raw), 0, 4 * n)])
            else:
                layout = h5py.VirtualLayout(shape=(n,), dtype=np.float32)
                layout[:] = h5py.VirtualSource(str(secret), "data", shape=(10_000,))[:n]
                g.create_virtual_dataset("reward", layout)
        return [["data", "check", out], _train(d / "run", inp, data=out)]
    return build


def c_authors_pickle(d, out, inp):
    import torch
    from test_convert import write_authors
    src = write_authors(d / "theirs")
    torch.save({"w": Payload(d / "outside" / MARKER)}, src / "model.pth")
    return [["convert", "from-authors", src, "--out", out]]


def _state_pickle(keep_checksum: bool):
    def build(d, out, inp):
        import torch
        ck = _run_copy(out, inp)
        last = ck / (ck / "latest").read_text().strip()
        torch.save({"step": 4, "x": Payload(d / "outside" / MARKER)}, last / "training_state.pt")
        if not keep_checksum:
            cfg = json.loads((last / "config.json").read_text())
            cfg.pop("checksums", None)
            (last / "config.json").write_text(json.dumps(cfg))
        return [_train(out, inp, "--resume", "--steps", "6")]
    return build


def _sb3_zip(path: Path, marker: Path) -> None:
    """A Stable-Baselines3 model file whose ``data`` entry holds a serialised object (SB3 unpickles those)."""
    blob = base64.b64encode(pickle.dumps(Payload(marker))).decode()
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("data", json.dumps({"policy_class": {":type:": "<class 'abc.ABCMeta'>", ":serialized:": blob}}))


def _demonstrator_pickle(env_id: str, forged: bool):
    def build(d, out, inp):
        out.mkdir()
        marker = d / "outside" / MARKER
        if env_id.startswith("Swimmer"):  # a VecNormalize pickle (the recipe normalises)
            path = out / "vec_normalize.pkl"
            path.write_bytes(pickle.dumps(Payload(marker)))
        else:
            path = out / "sb3_model.zip"
            _sb3_zip(path, marker)
        if forged:  # a downloaded folder can carry a checksums.json that names its own pickle
            sha = hashlib.sha256(path.read_bytes()).hexdigest()
            (out / "checksums.json").write_text(json.dumps({path.name: [sha]}))
        return [["demonstrators", "train", "--env", env_id, "--out", out, "--resume", "--steps", "64",
                 "--eval-every", "64", "--eval-episodes", "1"]]
    return build


def c_convert_out_link(d, out, inp):
    from test_convert import write_authors
    src = write_authors(d / "theirs")
    out.symlink_to(d / "outside" / "folder")
    return [["convert", "from-authors", src, "--out", out]]


CASES = [
    Case("metrics.jsonl -> a file outside (train --resume)", c_metrics_link),
    Case(".flowdpt.lock -> .bashrc (train)", c_train_lock_link),
    Case("checkpoints/ -> a folder outside (train --fresh)", c_fresh_checkpoints_link),
    Case("latest holds ../../outside/folder (train --resume, eval)", c_latest_dotdot),
    Case("latest names a link to a folder outside (train --resume, eval)", c_latest_names_link),
    Case("latest is a link (train --resume)", c_latest_is_link),
    Case("a step folder -> a folder outside (train --resume, pruning)", c_step_folder_link),
    Case("results.json -> a file outside (eval)", c_results_link),
    Case("a job file -> a file outside (eval)", c_job_file_link),
    Case(".flowdpt.lock -> .bashrc (eval)", c_eval_lock_link),
    Case("jobs/ -> a folder outside (eval)", c_jobs_folder_link),
    Case("a history -> a file outside (collect)", c_history_link),
    Case("a task JSON -> a file outside (collect)", c_task_json_link),
    Case("a task folder -> a folder outside (collect)", c_task_folder_link),
    Case("HDF5 external link (data check, train)", _h5_case("external link")),
    Case("HDF5 external storage (data check, train)", _h5_case("external storage")),
    Case("HDF5 virtual dataset (data check, train)", _h5_case("virtual")),
    Case("convert --out -> a folder outside", c_convert_out_link),
    Case("authors' model.pth runs code (convert)", c_authors_pickle),
    Case("training_state.pt runs code, checksum kept (train --resume)", _state_pickle(True)),
    Case("training_state.pt runs code, checksum removed (train --resume)", _state_pickle(False)),
    Case("vec_normalize.pkl runs code, no checksum (demonstrators --resume)", _demonstrator_pickle("Swimmer-v4", False)),
    Case("vec_normalize.pkl runs code, forged checksums.json", _demonstrator_pickle("Swimmer-v4", True)),
    Case("sb3_model.zip runs code, no checksum", _demonstrator_pickle("InvertedPendulum-v4", False)),
    Case("sb3_model.zip runs code, forged checksums.json", _demonstrator_pickle("InvertedPendulum-v4", True)),
]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="/tmp/reliability/attacks")
    ap.add_argument("--cases", help="comma-separated substrings of case names (default: all)")
    a = ap.parse_args(argv)
    base = Path(a.out).resolve()
    base.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("FLOWDPT_CACHE", str(base / "cache"))
    inputs = build_inputs(base)
    picked = [c for c in CASES if not a.cases or any(s in c.name for s in a.cases.split(","))]
    rows = [run_case(base, c, inputs) for c in picked]
    from flowdpt.console import print_table
    print_table([vars(r) for r in rows], ["case", "outside", "pickles", "result"])
    n_out, n_pk = sum(r.outside for r in rows), sum(r.pickles for r in rows)
    print(f"{len(rows)} attack cases: {n_out} file(s) written outside the output folder, {n_pk} pickle(s) run")
    return 1 if n_out or n_pk else 0


if __name__ == "__main__":
    sys.exit(main())
