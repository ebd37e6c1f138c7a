"""benchmarks/bench.py, run as a user runs it: a script of the checkout, in a subprocess."""
from __future__ import annotations

import json
import subprocess
import sys

from conftest import REPO, cli_env

BENCH = [sys.executable, str(REPO / "benchmarks" / "bench.py")]


def _bench(args, timeout=300):
    return subprocess.run(BENCH + [str(a) for a in args], capture_output=True, text=True, env=cli_env(),
                          timeout=timeout, cwd=str(REPO))


def test_bench_eval_compares_batched_with_one_task_at_a_time(tiny_run, tmp_path):
    out = tmp_path / "bench.json"
    p = _bench(["eval", tiny_run.ckpt, "--tasks", "point-goal/*", "--json", out])
    assert p.returncode == 0, p.stderr
    assert "actions/s" in p.stdout and "speed-up" in p.stdout
    r = json.loads(out.read_text())["eval"]
    assert r["group"] == "point-goal" and r["tasks"] >= 2
    assert r["batched"]["actions"] == r["one_task_at_a_time"]["actions"] == r["tasks"] * 3 * 20
    assert r["max_abs_return_diff"] < 1e-4  # the same episodes, up to float rounding


def test_bench_needs_a_mode():
    p = _bench([])
    assert p.returncode == 2 and "throughput,layouts,eval,action" in p.stderr


def test_bench_of_a_missing_checkpoint_is_one_error_line(tmp_path):
    p = _bench(["action", tmp_path / "none"])
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip().startswith("bench: error:") and len(p.stderr.strip().splitlines()) == 1
