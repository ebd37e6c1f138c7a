"""``torchrun --standalone --nproc-per-node 2 -m flowdpt.cli train`` on CPU (gloo) runs to completion, writes a
checkpoint, and gives the same loss-curve shape as one process."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest

from conftest import REPO, TINY_MODEL

STEPS, LOG_EVERY = 80, 10


def _yaml(path, out, root):
    model = "\n".join(f"  {k}: {v}" for k, v in {**TINY_MODEL, "context_len": 16}.items())
    path.write_text(f"steps: {STEPS}\nbatch_size: 8\nseed: 3\nlog_every: {LOG_EVERY}\nsave_every: 40\n"
                    f"device: cpu\nout_dir: {out}\nmodel:\n{model}\noptim:\n  lr: 0.003\n  warmup_ratio: 0.1\n"
                    f"data:\n  root: {root}\n")


def _env():
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", PYTHONHASHSEED="0")
    return env


def _torchrun() -> list[str]:
    exe = shutil.which("torchrun")
    return [exe] if exe else [sys.executable, "-m", "torch.distributed.run"]


def _losses(out):
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    return [r["step"] for r in rows], [r["loss"] for r in rows]


@pytest.fixture(scope="module")
def runs(collected, tmp_path_factory):
    d = tmp_path_factory.mktemp("ddp")
    one, two = d / "one", d / "two"
    _yaml(d / "one.yaml", one, collected.root)
    _yaml(d / "two.yaml", two, collected.root)
    p1 = subprocess.run([sys.executable, "-m", "flowdpt.cli", "train", "--config", str(d / "one.yaml"),
                         "--no-progress"], capture_output=True, text=True, env=_env(), cwd=str(REPO), timeout=300)
    p2 = subprocess.run(_torchrun() + ["--standalone", "--nproc-per-node", "2", "-m", "flowdpt.cli", "train",
                                       "--config", str(d / "two.yaml"), "--no-progress"],
                        capture_output=True, text=True, env=_env(), cwd=str(REPO), timeout=300)
    return one, two, p1, p2


def test_python_m_flowdpt_cli_has_a_main_guard():
    src = (REPO / "flowdpt" / "cli" / "__main__.py").read_text()
    assert 'if __name__ == "__main__":' in src and "sys.exit(main())" in src


def test_single_process_run(runs):
    one, _, p1, _ = runs
    assert p1.returncode == 0, p1.stderr[-3000:]
    assert "checkpoint:" in p1.stdout and (one / "checkpoints" / f"step-{STEPS:07d}" / "model.safetensors").exists()


def test_torchrun_two_processes_complete_and_write_a_checkpoint(runs):
    _, two, _, p2 = runs
    assert p2.returncode == 0, p2.stdout[-2000:] + p2.stderr[-4000:]
    ck = two / "checkpoints" / f"step-{STEPS:07d}"
    assert (ck / "model.safetensors").exists()
    # only rank 0 writes: one metrics row per log step, one "checkpoint:" line
    steps, _ = _losses(two)
    assert steps == list(range(LOG_EVERY, STEPS + 1, LOG_EVERY))
    assert p2.stdout.count("checkpoint:") == 1
    # the two ranks' RNG states were gathered into the training state (each rank its own seed)
    import torch
    st = torch.load(ck / "training_state.pt", weights_only=True)
    assert st["step"] == STEPS and len(st["rng"]) == 2
    assert not torch.equal(st["rng"][0]["torch"], st["rng"][1]["torch"])
    from flowdpt.training import load_checkpoint
    model, cfg, meta, _ = load_checkpoint(ck)
    assert set(model.cfg.groups) == {"linear-lqr", "point-goal"}


def test_same_loss_curve_shape_as_one_process(runs):
    one, two, p1, p2 = runs
    assert p1.returncode == 0 and p2.returncode == 0
    s1, l1 = _losses(one)
    s2, l2 = _losses(two)
    assert s1 == s2
    # both learn: the last logged losses (each a mean over 10 steps) are clearly below the first
    end1, end2 = sum(l1[-2:]) / 2, sum(l2[-2:]) / 2
    assert end1 < 0.85 * l1[0], l1
    assert end2 < 0.85 * l2[0], l2
    # same start (rank 0 initialises like the single process; DDP broadcasts its weights) and a similar end
    assert abs(l1[0] - l2[0]) < 0.15 * l1[0], (l1, l2)
    assert abs(end1 - end2) < 0.25 * l1[0], (l1, l2)
    # but not the same run: the second rank's data and noise entered the averaged gradients and losses
    assert l1 != l2
