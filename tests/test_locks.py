"""One writer per directory: a second collect or train on the same directory refuses with a clear message,
and a holder that is killed -9 leaves nothing stuck."""
from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from flowdpt.errors import FlowDPTError
from flowdpt.locks import LOCK_FILE, exclusive

from conftest import REPO, tiny_train_config

HOLD = ("import sys, time; sys.path.insert(0, {repo!r}); from flowdpt.locks import exclusive\n"
        "with exclusive({d!r}, 'a test holder'):\n    print('held', flush=True); time.sleep(600)")


def _holder(directory):
    p = subprocess.Popen([sys.executable, "-c", HOLD.format(repo=str(REPO), d=str(directory))],
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def test_a_second_holder_is_refused_and_a_killed_one_releases(tmp_path):
    p = _holder(tmp_path / "d")
    try:
        with pytest.raises(FlowDPTError, match=r"in use by a test holder \(pid \d+ on .*since"):
            with exclusive(tmp_path / "d", "me"):
                pass
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    with exclusive(tmp_path / "d", "me"):  # the kernel dropped the dead holder's lock
        with exclusive(tmp_path / "d", "me again"):  # re-entrant in one process
            assert (tmp_path / "d" / LOCK_FILE).exists()
    assert not (tmp_path / "d" / LOCK_FILE).exists()  # removed on release


def test_collect_and_train_refuse_a_directory_in_use(tmp_path, collected):
    from flowdpt.collection import CollectConfig, collect
    from flowdpt.collection.collect import task_dir
    from flowdpt.tasks import get_task
    from flowdpt.training import train
    out = tmp_path / "data"
    task = get_task("point-goal/angle-009.0")
    p = _holder(task_dir(out, task))
    try:
        with pytest.raises(FlowDPTError, match="in use by a test holder"):
            collect(task.name, out, CollectConfig(episodes=2, workers=1), progress=False)
        assert not list(task_dir(out, task).glob("*.h5"))  # nothing written beside the holder
    finally:
        p.kill()
        p.wait()
    run = tmp_path / "run"
    p = _holder(run)
    try:
        with pytest.raises(FlowDPTError, match="in use by a test holder"):
            train(tiny_train_config(collected.root, run, steps=1), progress=False)
    finally:
        p.kill()
        p.wait()
    time.sleep(0.1)
    assert train(tiny_train_config(collected.root, run, steps=1), progress=False)  # free again
