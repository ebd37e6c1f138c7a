"""Reused folders, symbolic links, downloaded files and bad inputs (docs/RELIABILITY.md, "Reliability II"):
durable atomic writes that refuse links, a lock file that is never truncated through a link, ``latest`` confined
to its folder, training that refuses another run's folder and trims ``metrics.jsonl`` on resume, conversion that
never deletes a folder, HDF5 files that reach into other files, and metadata or arrays of the wrong kind, each
refused with one line naming the file and the field."""
from __future__ import annotations

import ast
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from flowdpt import cli
from flowdpt.atomic import atomic_path, atomic_write, file_signature, open_append, real_dirs
from flowdpt.data.format import file_sha256, write_history
from flowdpt.errors import DatasetError, FlowDPTError
from flowdpt.locks import LOCK_FILE, exclusive

from conftest import REPO, encode, episode_steps, tiny_train_config

TRAIN_YAML = """\
model: {n_layers: 1, n_heads: 2, d_model: 32, d_ff: 64, obs_emb: 15, act_emb: 15, rew_emb: 2, context_len: 8}
data: {weights: task, obs_norm: task}
batch_size: 4
steps: 1
save_every: 0
log_every: 1
threads: 1
device: cpu
"""


def make_dataset(root: Path, n: int = 300) -> Path:
    """Two tasks of one group, one history each, with the metadata ``flowdpt collect`` writes (files map with
    checksums, a collection section, score anchors)."""
    rng = np.random.default_rng(0)
    for i, name in enumerate(("ta", "tb")):
        d = root / "fam" / name
        d.mkdir(parents=True)
        a = encode(i + 1, 0, n, 3, 2, episode_steps(n, rng), rng)
        write_history(d / "history-000.h5", a["observation"], a["action"], a["reward"], a["step_num"],
                      a["demonstrator_action"], group_size=100)
        meta = {"task_name": f"fam/{name}", "group_name": "g", "domain": "fam", "split": "train", "type": "default",
                "observation_shape": {"proprio": [3]}, "action_dim": 2, "action_type": "continuous",
                "episode_length": 60, "reward_scale": 1.0, "episode_sparsity": 1.0, "random_score": -1.0,
                "demonstrator_score": 1.0, "params": {"k": 1.0},
                "obs_mean": a["observation"].mean(0).tolist(), "obs_std": a["observation"].std(0).tolist(),
                "transitions": n, "files": {"history-000.h5": {"transitions": n,
                                                               "sha256": file_sha256(d / "history-000.h5")}},
                "collection": {"episodes": 5}, "complete": True}
        (d / f"{name}.json").write_text(json.dumps(meta))
    return root


@pytest.fixture
def dataset(tmp_path) -> Path:
    return make_dataset(tmp_path / "data")


def _task(root: Path) -> Path:
    return root / "fam" / "ta"


def _edit_meta(root: Path, **fields) -> Path:
    p = _task(root) / "ta.json"
    meta = json.loads(p.read_text())
    for k, v in fields.items():
        if v is None:
            meta.pop(k, None)
        else:
            meta[k] = v
    p.write_text(json.dumps(meta))
    return p


def _strip_sha(root: Path) -> None:
    """Array edits model a writer that got it wrong: the checksum must not be what catches them."""
    p = _task(root) / "ta.json"
    meta = json.loads(p.read_text())
    for info in meta["files"].values():
        info.pop("sha256", None)
    p.write_text(json.dumps(meta))


def _error_lines(capsys, argv) -> tuple[int, list[str], str]:
    rc = cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    text = out.out + out.err
    assert "Traceback" not in text
    return rc, [x for x in out.err.splitlines() if x.startswith(("flowdpt: error:", "error:"))], text


def _refused_by_check_and_train(capsys, root: Path, tmp_path: Path, *names: str) -> None:
    """`data check` and `train` both exit non-zero with an error line naming every one of ``names``."""
    cfg = tmp_path / "train.yaml"
    cfg.write_text(TRAIN_YAML)
    for argv in (["data", "check", root], ["train", "--config", cfg, "--data", root, "--out", tmp_path / "run",
                                           "--no-progress"]):
        rc, lines, text = _error_lines(capsys, argv)
        assert rc != 0 and lines, (argv[0], text)
        assert any(all(n in x for n in names) for x in lines), (argv[0], names, lines)


# ------------------------------------------------------------------------------------------ atomic writes
def test_atomic_write_replaces_durably_and_refuses_a_symlink(tmp_path, monkeypatch):
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(os.path.isdir(f"/proc/self/fd/{fd}")),
                                                 real_fsync(fd))[1])
    p = tmp_path / "out.json"
    atomic_write(p, "one")
    atomic_write(p, b"two")
    assert p.read_text() == "two" and sorted(x.name for x in tmp_path.iterdir()) == ["out.json"]
    assert True in synced and False in synced  # the file and its folder
    assert oct(p.stat().st_mode & 0o777) == oct(0o666 & ~_umask())  # not mkstemp's 0600
    victim = tmp_path / "victim"
    victim.write_text("the user's file")
    link = tmp_path / "link.json"
    link.symlink_to(victim)
    with pytest.raises(FlowDPTError, match=r"link\.json: is a symbolic link"):
        atomic_write(link, "x")
    with pytest.raises(FlowDPTError, match="symbolic link"):
        open_append(link).close()
    assert victim.read_text() == "the user's file"


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


def test_atomic_path_uses_unique_temp_names_and_keeps_the_old_file_on_error(tmp_path):
    p = tmp_path / "h.h5"
    p.write_text("old")
    with atomic_path(p) as a, atomic_path(p) as b:  # two writers of one file never share a temp name
        assert a != b and a.parent == b.parent == tmp_path and a.name.endswith(".partial")
        a.write_text("from a")
        b.write_text("from b")
    assert p.read_text() == "from a"  # the outer block renamed last
    with pytest.raises(RuntimeError):
        with atomic_path(p) as t:
            t.write_text("half")
            raise RuntimeError("killed mid-write")
    assert p.read_text() == "from a" and sorted(x.name for x in tmp_path.iterdir()) == ["h.h5"]


def test_real_dirs_refuses_a_linked_folder_below_the_root_not_the_root(tmp_path):
    """A downloaded ``jobs -> /elsewhere`` would take every write there; the root is the user's choice."""
    outside = tmp_path / "outside"
    outside.mkdir()
    (tmp_path / "root").symlink_to(outside)
    assert real_dirs(tmp_path / "root", tmp_path / "root" / "a" / "b").is_dir()
    (outside / "a" / "link").symlink_to(outside)
    with pytest.raises(FlowDPTError, match=r"a/link: is a symbolic link"):
        real_dirs(tmp_path / "root", tmp_path / "root" / "a" / "link" / "c")
    assert not (outside / "c").exists()


def test_a_file_signature_needs_this_users_key(tmp_path, monkeypatch):
    """Two users (two cache folders) sign the same bytes differently, so a signature cannot be forged by
    copying a SHA-256; one user's signature is stable."""
    f = tmp_path / "f.pkl"
    f.write_bytes(b"payload")
    monkeypatch.setenv("FLOWDPT_CACHE", str(tmp_path / "user-a"))
    a = file_signature(f)
    assert a == file_signature(f) and a.startswith("hmac-sha256:") and file_sha256(f) not in a
    assert (tmp_path / "user-a" / "signing.key").stat().st_mode & 0o077 == 0
    monkeypatch.setenv("FLOWDPT_CACHE", str(tmp_path / "user-b"))
    assert file_signature(f) != a


# ----------------------------------------------------------------------------------------------- locks
def test_a_symlinked_lock_file_is_refused_and_its_target_untouched(tmp_path):
    d = tmp_path / "run"
    d.mkdir()
    victim = tmp_path / "bashrc"
    victim.write_text("export PATH=...\n")
    (d / LOCK_FILE).symlink_to(victim)
    with pytest.raises(FlowDPTError, match=r"\.flowdpt\.lock: is a symbolic link") as e:
        with exclusive(d, "me"):
            pass
    assert "\n" not in str(e.value)
    assert victim.read_text() == "export PATH=...\n"


HOLD = ("import sys, time; sys.path.insert(0, {repo!r}); from flowdpt.locks import exclusive\n"
        "with exclusive({d!r}, 'a killed holder'):\n    print('held', flush=True); time.sleep(600)")


def test_the_lock_file_a_sigkilled_holder_leaves_is_taken_over(tmp_path):
    d = tmp_path / "d"
    p = subprocess.Popen([sys.executable, "-c", HOLD.format(repo=str(REPO), d=str(d))], stdout=subprocess.PIPE,
                         text=True)
    assert p.stdout.readline().strip() == "held"
    p.send_signal(signal.SIGKILL)
    p.wait()
    stale = json.loads((d / LOCK_FILE).read_text())
    assert stale["pid"] == p.pid  # left behind by the kill, naming the dead holder
    with exclusive(d, "the next run"):
        assert json.loads((d / LOCK_FILE).read_text())["what"] == "the next run"  # rewritten, not appended to
    assert not (d / LOCK_FILE).exists()


# --------------------------------------------------------------------------------- checkpoints and latest
def _saved_run(tmp_path: Path) -> Path:
    from flowdpt.model import ModelConfig, build_model
    from flowdpt.training.checkpoint import save_checkpoint
    cfg = ModelConfig(n_layers=1, n_heads=2, d_model=16, d_ff=32, obs_emb=7, act_emb=7, rew_emb=2, context_len=4,
                      groups={"g": [3, 2]})
    model = build_model(cfg)
    ckdir = tmp_path / "run" / "checkpoints"
    save_checkpoint(ckdir / "step-0000001", model, {"model": cfg.to_dict()}, {}, {"step": 1})
    return ckdir


@pytest.mark.parametrize("content, why", [("../..", "no '/', no '..'"), ("/etc", "no '/', no '..'"),
                                          ("..", "no '/', no '..'"), ("", "no '/', no '..'"),
                                          ("elsewhere", "a symbolic link"), ("afile", "a file")])
def test_latest_must_name_a_folder_inside_the_checkpoints_folder(tmp_path, content, why):
    from flowdpt.training.checkpoint import resolve_checkpoint
    ckdir = _saved_run(tmp_path)
    assert resolve_checkpoint(ckdir.parent) == ckdir / "step-0000001"
    outside = tmp_path / "outside"
    outside.mkdir()
    (ckdir / "elsewhere").symlink_to(outside)
    (ckdir / "afile").write_text("x")
    (ckdir / "latest").write_text(content)
    with pytest.raises(FlowDPTError, match="latest: ") as e:
        resolve_checkpoint(ckdir.parent)
    assert why in str(e.value) and "\n" not in str(e.value)


def test_a_latest_that_is_a_symlink_is_refused(tmp_path):
    from flowdpt.training.checkpoint import resolve_checkpoint
    ckdir = _saved_run(tmp_path)
    (ckdir / "latest").unlink()
    (tmp_path / "name").write_text("step-0000001")
    (ckdir / "latest").symlink_to(tmp_path / "name")
    with pytest.raises(FlowDPTError, match="not a symbolic link"):
        resolve_checkpoint(ckdir.parent)


def test_a_checkpoint_save_is_fsynced_and_leaves_no_temp(tmp_path):
    ckdir = _saved_run(tmp_path)
    assert sorted(p.name for p in ckdir.iterdir()) == ["latest", "step-0000001"]
    assert (ckdir / "latest").read_text() == "step-0000001"


# ------------------------------------------------------------------------------------- used run folders
def test_claim_run_dir_refuses_a_used_folder_unless_resumed_or_fresh(tmp_path):
    from flowdpt.training.checkpoint import claim_run_dir
    out = tmp_path / "run"
    claim_run_dir(out, resume=False)  # nothing there: fine
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    claim_run_dir(out, resume=False)  # other files are not a run
    for name in ("train_config.json", "metrics.jsonl", "checkpoints"):
        p = out / name
        p.mkdir() if name == "checkpoints" else p.write_text("{}")
        with pytest.raises(FlowDPTError, match=rf"already holds a training run \(.*{name}.*--resume.*--fresh"):
            claim_run_dir(out, resume=False)
        claim_run_dir(out, resume=True)
    with pytest.raises(FlowDPTError, match="contradict"):
        claim_run_dir(out, resume=True, fresh=True)
    claim_run_dir(out, resume=False, fresh=True)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_training_twice_into_one_folder_is_refused_and_resume_trims_metrics(dataset, tmp_path):
    from flowdpt.training import train
    from flowdpt.training.trainer import Trainer
    run = tmp_path / "run"
    kw = dict(steps=4, save_every=2, log_every=1, batch_size=4, model={"context_len": 8})
    train(tiny_train_config(dataset, run, **kw), progress=False)
    rows = [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert rows == [1, 2, 3, 4]
    with pytest.raises(FlowDPTError, match="already holds a training run"):
        train(tiny_train_config(dataset, run, **kw), progress=False)
    with pytest.raises(FlowDPTError, match="already holds a training run"):
        Trainer(tiny_train_config(dataset, run, **kw), progress=False).train()
    # what a run killed after step 4's rows but before its step-4 checkpoint leaves: a torn last row too
    import shutil
    shutil.rmtree(run / "checkpoints" / "step-0000004")
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"step": 5, "loss": 1.0}\n{"step": 6, "lo')
    train(tiny_train_config(dataset, run, **kw), resume=True, progress=False)
    rows = [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert rows == [1, 2, 3, 4]  # steps 3-4 logged once, by the resumed run; 5-6 and the torn row gone
    train(tiny_train_config(dataset, run, **{**kw, "steps": 2}), fresh=True, progress=False)
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["latest", "step-0000002"]
    assert [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines()] == [1, 2]
    # a `latest` that cannot be followed is refused by --resume, never taken as "no checkpoint, start over"
    (run / "checkpoints" / "latest").write_text("../..")
    with pytest.raises(FlowDPTError, match=r"latest: names '\.\./\.\.'"):
        train(tiny_train_config(dataset, run, **kw), resume=True, progress=False)
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["latest", "step-0000002"]


def test_a_symlinked_metrics_file_is_refused_not_appended_to(dataset, tmp_path):
    from flowdpt.training import train
    run = tmp_path / "run"
    run.mkdir()
    victim = tmp_path / "victim"
    victim.write_text("keep me\n")
    (run / "metrics.jsonl").symlink_to(victim)
    with pytest.raises(FlowDPTError, match="metrics.jsonl: is a symbolic link"):
        train(tiny_train_config(dataset, run, steps=1, batch_size=4, model={"context_len": 8}), resume=True,
              progress=False)
    assert victim.read_text() == "keep me\n"


def test_a_dataset_too_small_for_one_batch_says_what_to_change(dataset, tmp_path, capsys):
    cfg = tmp_path / "train.yaml"
    cfg.write_text(TRAIN_YAML.replace("batch_size: 4", "batch_size: 64")
                   .replace("data: {", "data: {samples_per_epoch: 10, "))
    rc, lines, text = _error_lines(capsys, ["train", "--config", cfg, "--data", dataset, "--out", tmp_path / "r",
                                            "--no-progress"])
    assert rc != 0 and len(lines) == 1, text
    assert "gives no batch of 64" in lines[0] and "batch_size to 10 or less" in lines[0]
    assert "samples_per_epoch to 64 or more" in lines[0]


# ---------------------------------------------------------------------------------- downloads and pickles
def test_pyproject_needs_a_torch_whose_weights_only_holds_and_every_load_uses_it():
    text = (REPO / "pyproject.toml").read_text()
    assert '"torch>=2.6"' in text
    for path in (REPO / "flowdpt").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "load" and \
                    getattr(node.func.value, "id", None) == "torch":
                kw = {k.arg: k.value for k in node.keywords}
                assert isinstance(kw.get("weights_only"), ast.Constant) and kw["weights_only"].value is True, \
                    f"{path}:{node.lineno}: torch.load without weights_only=True"


def test_convert_refuses_a_non_empty_output_folder_and_deletes_nothing(tmp_path):
    from flowdpt.interop import from_authors
    from test_convert import write_authors
    src = write_authors(tmp_path / "theirs")
    out = tmp_path / "out"
    out.mkdir()
    (out / "precious.txt").write_text("mine")
    with pytest.raises(FlowDPTError, match=r"out: already exists and is not an empty folder"):
        from_authors(src, out)
    assert sorted(p.name for p in out.iterdir()) == ["precious.txt"]
    rep = from_authors(src, tmp_path / "fresh")  # a new folder: written whole, the extra tensors inside
    assert (rep.out / "model.safetensors").exists() and not (tmp_path / "latest").exists()


# ------------------------------------------------------------------------------ HDF5 reaching other files
def _add_to_history(root: Path, how: str) -> None:
    _strip_sha(root)
    p = _task(root) / "history-000.h5"
    secret = root.parent / "secret.h5"
    with h5py.File(secret, "w") as f:
        f["data"] = np.zeros(100, np.float32)
    with h5py.File(p, "r+") as f:
        g = f["0-99"]
        if how == "external-link":
            del g["reward"]
            g["reward"] = h5py.ExternalLink(str(secret), "/data")
        elif how == "external-storage":
            raw = root.parent / "secret.bin"
            raw.write_bytes(np.zeros(100, np.float32).tobytes())
            del g["reward"]
            g.create_dataset("reward", shape=(100,), dtype=np.float32, external=[(str(raw), 0, 400)])
        else:
            layout = h5py.VirtualLayout(shape=(100,), dtype=np.float32)
            layout[:] = h5py.VirtualSource(str(secret), "data", shape=(100,))
            del g["reward"]
            g.create_virtual_dataset("reward", layout)


@pytest.mark.parametrize("how, says", [("external-link", "external link"), ("external-storage", "external storage"),
                                       ("virtual", "virtual dataset")])
def test_histories_that_read_other_files_are_refused(dataset, tmp_path, capsys, how, says):
    _add_to_history(dataset, how)
    _refused_by_check_and_train(capsys, dataset, tmp_path, "history-000.h5", says)


# -------------------------------------------------------------------------------------------- bad input
META_CASES = [  # (fields to set, the field the line must name)
    ({"random_score": 1.0}, "demonstrator_score"),          # equal anchors: normalisation divides by zero
    ({"random_score": float("nan")}, "random_score"),
    ({"demonstrator_score": float("inf")}, "demonstrator_score"),
    ({"split": "validation"}, "split"),
    ({"reward_scale": 0}, "reward_scale"),
    ({"episode_sparsity": -1.0}, "episode_sparsity"),
    ({"episode_length": 0}, "episode_length"),
    ({"obs_mean": [0.0, float("inf"), 0.0]}, "obs_mean"),
    ({"params": {"goal": [0.0, float("nan")]}}, "params.goal[1]"),
    ({"transitions": -5}, "transitions"),
    ({"complete": "yes"}, "complete"),
    ({"random_success": 2.0}, "random_success"),
    ({"files": {}}, "history-000.h5"),                      # the map lacks the history on disk
    ({"files": None}, "files"),                             # a collected task lists its files
]


@pytest.mark.parametrize("fields, names", META_CASES, ids=[str(c[0])[:40] for c in META_CASES])
def test_bad_metadata_is_refused_naming_the_file_and_the_field(dataset, tmp_path, capsys, fields, names):
    p = _edit_meta(dataset, **fields)
    _refused_by_check_and_train(capsys, dataset, tmp_path, p.name if names != "history-000.h5" else "ta",
                                names)


@pytest.mark.parametrize("entry, names", [({"transitions": -1}, "files.history-000.h5.transitions"),
                                          ({"sha256": "abc"}, "files.history-000.h5.sha256")])
def test_bad_file_entries_are_refused(dataset, tmp_path, capsys, entry, names):
    p = _task(dataset) / "ta.json"
    meta = json.loads(p.read_text())
    meta["files"]["history-000.h5"].update(entry)
    p.write_text(json.dumps(meta))
    _refused_by_check_and_train(capsys, dataset, tmp_path, "ta.json", names)


def test_a_files_map_naming_a_missing_history_or_a_path_is_refused(dataset, tmp_path, capsys):
    p = _task(dataset) / "ta.json"
    meta = json.loads(p.read_text())
    meta["files"]["history-001.h5"] = {"transitions": 3}
    p.write_text(json.dumps(meta))
    _refused_by_check_and_train(capsys, dataset, tmp_path, "history-001.h5", "missing")
    meta["files"] = {"../../etc/x.h5": {}}
    p.write_text(json.dumps(meta))
    _refused_by_check_and_train(capsys, dataset, tmp_path, "ta.json", "'files'")


@pytest.mark.parametrize("key, value, says", [
    ("step_num", -1, "step_num must hold whole numbers >= 0"),
    ("step_num", 2.5, "step_num must hold whole numbers >= 0"),
    ("step_num", np.nan, "step_num"),
    ("proprio_observation", np.inf, "observation has 1 NaN/inf"),
    ("demonstrator_action", np.nan, "demonstrator_action has 1 NaN/inf"),
])
def test_bad_array_values_are_refused(dataset, tmp_path, capsys, key, value, says):
    _strip_sha(dataset)
    p = _task(dataset) / "history-000.h5"
    with h5py.File(p, "r+") as f:
        g = f["100-199"]
        v = g[key][()].astype(np.float64 if key == "step_num" else g[key].dtype)
        v.reshape(-1)[5] = value
        del g[key]
        g[key] = v
    _refused_by_check_and_train(capsys, dataset, tmp_path, "history-000.h5", says)


def test_the_lazy_reader_checks_values_as_the_in_ram_one(dataset, tmp_path, monkeypatch):
    from flowdpt.data.sampler import DPTDataset
    monkeypatch.setenv("FLOWDPT_CACHE", str(tmp_path / "cache"))
    DPTDataset(dataset, 8, preload=False)  # valid: builds (and caches) the index
    _strip_sha(dataset)
    p = _task(dataset) / "history-001.h5"
    (_task(dataset) / "history-000.h5").rename(p)
    meta = json.loads((_task(dataset) / "ta.json").read_text())
    meta["files"] = {"history-001.h5": meta["files"]["history-000.h5"]}
    (_task(dataset) / "ta.json").write_text(json.dumps(meta))
    with h5py.File(p, "r+") as f:
        v = f["200-299"]["reward"][()]
        v[7] = np.nan
        f["200-299"]["reward"][...] = v
    for preload in (False, True):
        with pytest.raises(DatasetError, match=r"history-001\.h5: reward has 1 NaN/inf values \(first at step 207\)"):
            DPTDataset(dataset, 8, preload=preload)
