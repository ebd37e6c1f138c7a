"""The experiments' stage runner on stages that write files: done stages are skipped, unfinished and changed ones
rerun by their rule, a change without one is refused, and a running stage keeps its time on disk."""
from __future__ import annotations

import json
import time

import pytest

from flowdpt.errors import FlowDPTError
from flowdpt.experiments.stages import Runner, Stage


def pipeline(out, ran: list[str], size: int = 3, redo=None, fail: str = ""):
    """collect writes ``size`` lines, train their sum, report prints it; ``fail``: the stage that dies once."""
    def collect():
        ran.append("collect")
        (out / "data.txt").write_text("\n".join(map(str, range(size))))

    def train():
        ran.append("train")
        if fail == "train" and not (out / "failed").exists():
            (out / "failed").touch()
            raise KeyboardInterrupt
        (out / "model.txt").write_text(str(sum(map(int, (out / "data.txt").read_text().split()))))

    data = {"size": size}
    return Runner(out, [Stage("collect", collect, data, [out / "data.txt"], redo=redo),
                        Stage("train", train, {**data, "lr": 1}, [out / "model.txt"], redo=redo),
                        Stage("report", lambda: ran.append("report"))])


def test_done_stages_are_skipped_and_unfinished_ones_rerun(tmp_path, capsys):
    ran: list[str] = []
    with pytest.raises(KeyboardInterrupt):
        pipeline(tmp_path, ran, fail="train").run()
    assert ran == ["collect", "train"]
    pipeline(tmp_path, ran, fail="train").run()  # collect is done; train did not finish
    assert ran == ["collect", "train", "train", "report"] and (tmp_path / "model.txt").read_text() == "3"
    assert "[collect] done already" in capsys.readouterr().out
    pipeline(tmp_path, ran).run(["train", "report"])
    assert ran[-1:] == ["report"]  # train is done: only the report again
    (tmp_path / "model.txt").unlink()  # a done stage whose output went is run again
    pipeline(tmp_path, ran).run()
    assert ran[-2:] == ["train", "report"]
    with pytest.raises(FlowDPTError, match=r"unknown stage\(s\) \['evaluate'\]"):
        pipeline(tmp_path, ran).run(["evaluate"])


def test_changed_inputs_rerun_by_their_rule_or_are_refused(tmp_path, capsys):
    ran: list[str] = []
    pipeline(tmp_path, ran).run()
    with pytest.raises(FlowDPTError) as e:  # no rule drops the old outputs: refused before anything runs
        pipeline(tmp_path, ran, size=4).run()
    assert "\n" not in str(e.value) and "collect inputs changed" in str(e.value) and "size: 3 -> 4" in str(e.value)
    assert "another --out" in str(e.value) and ran == ["collect", "train", "report"]
    with pytest.raises(FlowDPTError, match=r"run the collect stage before train"):
        pipeline(tmp_path, ran, size=4, redo=lambda: None).run(["train"])
    dropped: list[str] = []
    pipeline(tmp_path, ran, size=4, redo=lambda: dropped.append("x")).run()
    assert dropped == ["x", "x"] and ran[3:] == ["collect", "train", "report"]
    assert "command changed since" in capsys.readouterr().out
    assert (tmp_path / "model.txt").read_text() == "6"
    assert json.loads((tmp_path / "stages.json").read_text())["train"] == {"size": 4, "lr": 1}


def test_a_running_stage_keeps_its_time_on_disk(tmp_path):
    """A killed run keeps (nearly) all of its stage time: the runner writes it while the stage runs."""
    (tmp_path / "timings.json").write_text(json.dumps({"stages": {"evaluate": 100.0}, "runs": []}))
    seen = {}

    def evaluate():
        time.sleep(0.3)
        seen.update(json.loads((tmp_path / "timings.json").read_text()))
    Runner(tmp_path, [Stage("evaluate", evaluate)], every=0.05).run()
    assert seen["running"] == "evaluate" and 100.1 < seen["stages"]["evaluate"] < 101.0
    assert 0.1 < seen["runs"][-1]["evaluate"] < 1.0
    assert json.loads((tmp_path / "timings.json").read_text())["stages"]["evaluate"] > 100.3
