"""``data merge`` survives kill -9 (with --move too) and ends as an uninterrupted merge; merge, convert and
analyze refuse a folder another writer holds, and take over the lock a SIGKILLed holder left."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from flowdpt.collection import CollectConfig, collect, task_dir
from flowdpt.data.check import merge_datasets
from flowdpt.data.format import find_task_dirs, metadata_path
from flowdpt.errors import FlowDPTError
from flowdpt.locks import LOCK_FILE
from flowdpt.tasks import get_task

from conftest import REPO
from test_locks import _holder

N = 8  # tasks per source


@pytest.fixture(scope="module")
def one_task(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("one")
    collect("point-goal/angle-000.0", root, CollectConfig(episodes=5, score_episodes=1, workers=1), progress=False)
    return task_dir(root, get_task("point-goal/angle-000.0"))


def make_sources(base: Path, one: Path) -> list[Path]:
    """Two shards of N complete tasks each (copies of one task under other folder names)."""
    out = []
    for s in range(2):
        src = base / f"shard-{s}"
        for i in range(N):
            d = src / "point-goal" / f"t{s}-{i:02d}"
            shutil.copytree(one, d)
            (d / f"{one.name}.json").rename(metadata_path(d))
        out.append(src)
    return out


def tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


MERGE = ("import sys; sys.path.insert(0, {repo!r}); from flowdpt.data.check import merge_datasets\n"
         "merge_datasets({out!r}, {srcs!r}, move={move!r})")


@pytest.mark.parametrize("where", ["same", "across"])
def test_a_killed_merge_move_reruns_to_the_uninterrupted_result(tmp_path, one_task, where):
    """kill -9 of `data merge --move` after 1, 6 and 11 of 16 tasks, then reruns: out equals an
    uninterrupted merge's, the sources hold no task, nothing is left in a temp folder. ``across``: the sources
    on another file system (/dev/shm), where a move is copy, fsync, rename, remove."""
    shm = Path("/dev/shm")
    if where == "across" and not (shm.is_dir() and os.stat(shm).st_dev != os.stat(tmp_path).st_dev):
        pytest.skip("no second file system to move across")
    ref_out = tmp_path / "ref"
    merge_datasets(ref_out, make_sources(tmp_path / "ref-src", one_task), move=True)
    want = tree(ref_out)
    assert len([d for d in find_task_dirs(ref_out)]) == 2 * N
    base = Path(tempfile.mkdtemp(dir=shm)) if where == "across" else tmp_path / "src"
    try:
        srcs = [str(s) for s in make_sources(base, one_task)]
        out = tmp_path / "out"
        mid = 0
        for after in (1, 6, 11):
            p = subprocess.Popen([sys.executable, "-c", MERGE.format(repo=str(REPO), out=str(out), srcs=srcs,
                                                                      move=True)])
            while p.poll() is None and len(list(out.glob("point-goal/t*"))) < after:
                time.sleep(0.0005)
            p.send_signal(signal.SIGKILL)
            p.wait()
            mid += 0 < len(list(out.glob("point-goal/t*"))) < 2 * N
        assert mid >= 2, "the kills should land half-way through the merge"
        merge_datasets(out, srcs, move=True)
        assert tree(out) == want
        assert not any(list(find_task_dirs(Path(s))) for s in srcs)
        assert not [p for p in out.rglob("*") if p.name.endswith((".merging", ".merged", LOCK_FILE))]
    finally:
        if where == "across":
            shutil.rmtree(base, ignore_errors=True)


def test_a_task_stranded_in_the_old_fixed_temp_name_is_recovered(tmp_path, one_task):
    """What a kill between the move and the rename of the old merge left: the task only in DEST.merging."""
    src = make_sources(tmp_path / "src", one_task)
    out = tmp_path / "out"
    ref = tmp_path / "ref"
    merge_datasets(ref, make_sources(tmp_path / "ref-src", one_task))
    stranded = out / "point-goal" / "t0-03.merging"
    stranded.parent.mkdir(parents=True)
    os.rename(src[0] / "point-goal" / "t0-03", stranded)
    half = out / "point-goal" / ".t0-04.x1y2.merging"  # a copy a kill left half-way
    shutil.copytree(src[0] / "point-goal" / "t0-04", half)
    (half / "history-000.h5").write_bytes(b"torn")
    merge_datasets(out, src)
    assert tree(out) == tree(ref)


def test_merge_refuses_a_folder_in_use_and_takes_over_a_killed_holders_lock(tmp_path, one_task):
    srcs = make_sources(tmp_path / "src", one_task)
    out = tmp_path / "out"
    p = _holder(out)
    try:
        with pytest.raises(FlowDPTError) as e:
            merge_datasets(out, srcs, move=True)
        assert "\n" not in str(e.value) and f"{out} is in use by a test holder" in str(e.value)
        assert not list(out.glob("point-goal")) and all(list(find_task_dirs(s)) for s in srcs)  # nothing moved
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    assert (out / LOCK_FILE).exists()  # the killed holder's file, no longer locked
    assert merge_datasets(out, srcs, move=True) == 2 * N
    assert not (out / LOCK_FILE).exists()


def test_convert_refuses_a_folder_in_use_and_takes_over_a_killed_holders_lock(tmp_path):
    from flowdpt.interop.authors import from_authors
    from test_convert import write_authors
    src, out = write_authors(tmp_path / "authors"), tmp_path / "ours"
    p = _holder(out)
    try:
        with pytest.raises(FlowDPTError) as e:
            from_authors(src, out)
        assert "\n" not in str(e.value) and f"{out} is in use by a test holder" in str(e.value)
        assert [x.name for x in out.iterdir()] == [LOCK_FILE]  # nothing written beside the holder
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    from_authors(src, out)  # the dead holder's lock file does not make `out` a used folder
    assert (out / "model.safetensors").exists() and not (out / LOCK_FILE).exists()
    with pytest.raises(FlowDPTError, match="already exists and is not an empty folder"):
        from_authors(src, out)  # a finished conversion is still never replaced
    bad = tmp_path / "never"
    with pytest.raises(FlowDPTError):
        from_authors(tmp_path / "missing", bad)
    assert not bad.exists()  # a failed conversion leaves no folder behind


def test_analyze_refuses_a_folder_in_use(tmp_path):
    from flowdpt.evaluation import analyses
    p = _holder(tmp_path / "an")
    try:
        with pytest.raises(FlowDPTError, match="in use by a test holder"):
            analyses.save(tmp_path / "an", {"analysis": "belief"})
        assert not (tmp_path / "an" / "belief.json").exists()
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    analyses.save(tmp_path / "an", {"analysis": "belief"})
    assert (tmp_path / "an" / "belief.json").exists() and not (tmp_path / "an" / LOCK_FILE).exists()


def test_demonstrator_resume_unpickles_only_what_flowdpt_wrote(tmp_path):
    """`demonstrators train --resume` loads sb3_model.zip / vec_normalize.pkl only if their signature is the one
    this user's flowdpt recorded when it wrote them: a pickle put there by someone else is refused, never run,
    also when it comes with a checksums.json naming its own SHA-256."""
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("mujoco")
    import pickle
    from flowdpt.demonstrators.train import CHECKSUMS, train_demonstrator
    out = tmp_path / "demo"
    kw = dict(algo="sac", eval_every=100, eval_episodes=1, progress=False)
    train_demonstrator("Swimmer-v4", out, steps=100, **kw)  # Swimmer: VecNormalize too
    sums = json.loads((out / CHECKSUMS).read_text())
    assert set(sums) == {"sb3_model.zip", "vec_normalize.pkl"} and all(len(v) == 1 for v in sums.values())
    train_demonstrator("Swimmer-v4", out, steps=200, resume=True, **kw)  # its own files: resumed
    assert json.loads((out / "train_log.json").read_text())["evals"][-1]["steps"] == 200

    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))
    good = (out / "vec_normalize.pkl").read_bytes()
    (out / "vec_normalize.pkl").write_bytes(pickle.dumps(Evil()))
    with pytest.raises(FlowDPTError) as e:
        train_demonstrator("Swimmer-v4", out, steps=300, resume=True, **kw)
    msg = str(e.value)
    assert "\n" not in msg and "vec_normalize.pkl: its signature is not" in msg and "refusing" in msg
    assert not marker.exists()
    import hashlib
    forged = {**sums, "vec_normalize.pkl": [hashlib.sha256((out / "vec_normalize.pkl").read_bytes()).hexdigest()]}
    (out / CHECKSUMS).write_text(json.dumps(forged))
    with pytest.raises(FlowDPTError, match="its signature is not"):
        train_demonstrator("Swimmer-v4", out, steps=300, resume=True, **kw)
    assert not marker.exists()
    (out / "vec_normalize.pkl").write_bytes(good)
    (out / CHECKSUMS).unlink()
    with pytest.raises(FlowDPTError, match=r"vec_normalize.pkl: no checksum recorded"):
        train_demonstrator("Swimmer-v4", out, steps=300, resume=True, **kw)
