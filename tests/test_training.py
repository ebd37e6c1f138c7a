"""Training: optimizer groups, the LR schedule, config loading, checkpoints (round trip, atomicity), the
checkpoint metadata, and exact resume with the real Trainer on the small collected dataset."""
from __future__ import annotations

import json
import math
import shutil
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from flowdpt.errors import FlowDPTError
from flowdpt.model import FlowDPT, ModelConfig
from flowdpt.model.flowdpt import TimeFourier
from flowdpt.training import (TrainConfig, Trainer, configure_optimizer, load_checkpoint, resolve_checkpoint,
                              save_checkpoint, warmup_cosine)
from flowdpt.training.checkpoint import CONFIG_FILE, META_FILE, MODEL_FILE, settings_sha256

from conftest import TINY_MODEL, tiny_train_config


def tiny_model(seed=0, **kw) -> FlowDPT:
    torch.manual_seed(seed)
    return FlowDPT(ModelConfig(**{**TINY_MODEL, "groups": {"ga": [3, 2], "gb": [4, 1]}, **kw}))


# ------------------------------------------------------------------------------------------- optimizer
def test_weight_decay_only_on_linear_weights_every_parameter_once():
    model = tiny_model()
    opt = configure_optimizer(model, 1e-3, (0.9, 0.99), 0.1)
    decay, no_decay = opt.param_groups
    assert decay["weight_decay"] == 0.1 and no_decay["weight_decay"] == 0.0
    ids_d, ids_n = [id(p) for p in decay["params"]], [id(p) for p in no_decay["params"]]
    all_ids = [id(p) for p in model.parameters()]
    assert sorted(ids_d + ids_n) == sorted(all_ids)          # every parameter exactly once
    assert len(set(ids_d + ids_n)) == len(ids_d) + len(ids_n)
    linear_w = {id(m.weight) for m in model.modules() if isinstance(m, torch.nn.Linear)}
    assert set(ids_d) == linear_w
    names = {id(p): n for n, p in model.named_parameters()}
    nd = {names[i] for i in ids_n}
    assert "encoder.bos" in nd
    assert any(n.endswith("time_emb.freqs") for n in nd)
    owners = {id(p): type(m) for m in model.modules() for _, p in m.named_parameters(recurse=False)}
    assert any(owners[i] is torch.nn.LayerNorm for i in ids_n)               # norms
    assert any(owners[i] is torch.nn.Linear for i in ids_n)                  # Linear biases
    assert all(names[i].endswith("bias") for i in ids_n if owners[i] is torch.nn.Linear)
    assert all(owners[i] is torch.nn.Linear and names[i].endswith("weight") for i in ids_d)
    assert opt.defaults["betas"] == (0.9, 0.99)


def test_freqs_are_not_decayed_even_when_they_are_the_only_parameter():
    opt = configure_optimizer(TimeFourier(8, 1.0, 1000.0), 1e-3, (0.9, 0.99), 0.5)
    assert len(opt.param_groups[0]["params"]) == 0 and len(opt.param_groups[1]["params"]) == 1


def test_warmup_cosine_shape():
    f = warmup_cosine(100, 0.1, 0.1)
    vals = [f(s) for s in range(101)]
    # linear warmup over 10 steps up to 1
    assert vals[:10] == pytest.approx([(s + 1) / 10 for s in range(10)])
    assert vals[10] == pytest.approx(1.0)
    # then cosine down to min_ratio at the end, monotone
    assert all(a >= b - 1e-12 for a, b in zip(vals[10:], vals[11:]))
    assert vals[55] == pytest.approx(0.1 + 0.9 * 0.5, abs=1e-9)  # half-way through the cosine
    assert vals[32] == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 22 / 90)))
    assert vals[100] == pytest.approx(0.1) and f(150) == pytest.approx(0.1)
    g = warmup_cosine(10, 0.0)  # no warmup asked: still at least one step, then down to 0
    assert g(0) == 1.0 and g(10) == pytest.approx(0.0, abs=1e-12)


def test_scheduler_drives_the_optimizer_lr():
    model = tiny_model()
    opt = configure_optimizer(model, 2e-3, (0.9, 0.99), 0.0)
    f = warmup_cosine(20, 0.25)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, f)
    for step in range(20):
        assert opt.param_groups[0]["lr"] == pytest.approx(2e-3 * f(step))
        assert opt.param_groups[1]["lr"] == pytest.approx(2e-3 * f(step))
        opt.step()
        sched.step()


# ---------------------------------------------------------------------------------------------- config
def test_train_config_unknown_keys_are_named():
    with pytest.raises(ValueError, match="stepz"):
        TrainConfig.from_dict({"stepz": 3})
    with pytest.raises(ValueError, match=r"OptimConfig.*'lrr'"):
        TrainConfig.from_dict({"optim": {"lrr": 1e-3}})
    with pytest.raises(ValueError, match="n_layer"):
        TrainConfig.from_dict({"model": {"n_layer": 3}})


def test_train_config_round_trips_through_json_and_yaml(tmp_path):
    cfg = tiny_train_config("data", tmp_path / "run", steps=7)
    back = TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg and isinstance(back.optim.betas, tuple) and isinstance(back.model, ModelConfig)
    y = tmp_path / "c.yaml"
    y.write_text("steps: 12\nmodel:\n  n_layers: 2\n  n_heads: 2\n  d_model: 32\n  d_ff: 64\n  obs_emb: 15\n"
                 "  act_emb: 15\n  rew_emb: 2\noptim:\n  betas: [0.8, 0.9]\ndata:\n  root: somewhere\n")
    c = TrainConfig.from_yaml(y)
    assert c.steps == 12 and c.model.d_model == 32 and c.optim.betas == (0.8, 0.9) and c.data.root == "somewhere"
    assert c.optim.lr == TrainConfig().optim.lr  # untouched fields keep their defaults


# ----------------------------------------------------------------------------------------- checkpoints
def _cfg_dict(model):
    return {"model": model.cfg.to_dict(), "steps": 1}


def test_checkpoint_round_trip(tmp_path):
    model = tiny_model(seed=4)
    meta = {"t/a": {"group_name": "ga", "obs_mean": [0.0, 1.0, 2.0]}}
    ck = save_checkpoint(tmp_path / "checkpoints" / "step-0000001", model, _cfg_dict(model), meta, {"step": 1})
    assert sorted(p.name for p in ck.iterdir()) == sorted([MODEL_FILE, CONFIG_FILE, META_FILE, "training_state.pt"])
    cfg = json.loads((ck / CONFIG_FILE).read_text())
    assert cfg["model_type"] == "FMDPT"
    with safe_open(ck / MODEL_FILE, "pt") as f:
        assert f.metadata()["model_type"] == "FMDPT"
    m2, config, metadata, path = load_checkpoint(ck)
    assert path == ck and metadata == meta and config["model"] == model.cfg.to_dict()
    assert m2.cfg == model.cfg
    sd1, sd2 = model.state_dict(), m2.state_dict()
    assert sd1.keys() == sd2.keys() and all(torch.equal(sd1[k], sd2[k]) for k in sd1)
    # the latest pointer and the run-dir forms resolve to it
    assert resolve_checkpoint(tmp_path / "checkpoints") == ck
    assert resolve_checkpoint(tmp_path) == ck
    # a mismatching config is refused with a message
    bad = json.loads((ck / CONFIG_FILE).read_text())
    bad["model"]["groups"] = {"ga": [3, 2]}
    (ck / CONFIG_FILE).write_text(json.dumps(bad))
    with pytest.raises(FlowDPTError, match="its settings differ from the sha256"):
        load_checkpoint(ck)  # an edit is caught by the checksum first ...
    bad["checksums"][CONFIG_FILE] = settings_sha256(bad)  # ... and, re-signed, by the weights check
    (ck / CONFIG_FILE).write_text(json.dumps(bad))
    with pytest.raises(FlowDPTError, match="do not match"):
        load_checkpoint(ck)


@pytest.mark.parametrize("drop", ["checksums", CONFIG_FILE, META_FILE, MODEL_FILE])
def test_checkpoint_checksums_cannot_be_switched_off_by_deleting_a_key(tmp_path, drop):
    """config.json's record covers its own settings, metadata.json and the weights; a deleted record or entry
    is refused like a changed file, and so is an edited metadata.json."""
    model = tiny_model()
    ck = save_checkpoint(tmp_path / "step-0000001", model, _cfg_dict(model), {"t": {"group_name": "ga"}},
                         latest=False)
    good = (ck / CONFIG_FILE).read_text()
    cfg = json.loads(good)
    if drop == "checksums":
        del cfg["checksums"]
    else:
        del cfg["checksums"][drop]
    (ck / CONFIG_FILE).write_text(json.dumps(cfg))
    with pytest.raises(FlowDPTError, match=r"config.json: no checksums? of"):
        load_checkpoint(ck)
    (ck / CONFIG_FILE).write_text(good)
    (ck / META_FILE).write_text(json.dumps({"t": {"group_name": "ga", "obs_mean": [0.0]}}))
    with pytest.raises(FlowDPTError, match=r"metadata.json: contents differ from the sha256"):
        load_checkpoint(ck)


def test_crash_mid_save_never_leaves_a_half_checkpoint(tmp_path):
    model = tiny_model()
    ckdir = tmp_path / "run" / "checkpoints"
    good = save_checkpoint(ckdir / "step-0000010", model, _cfg_dict(model), {}, {"step": 10})
    # a crash during the next save: its temp dir exists, partly written, and was never renamed
    tmp = ckdir / "step-0000020.tmp"
    tmp.mkdir()
    (tmp / MODEL_FILE).write_bytes(b"half a file")
    assert not (ckdir / "step-0000020").exists()
    assert resolve_checkpoint(tmp_path / "run") == good
    assert load_checkpoint(tmp_path / "run")[3] == good
    # the temp dir never counts, even without a `latest` pointer; the newest complete checkpoint does
    (ckdir / "latest").unlink()
    assert resolve_checkpoint(tmp_path / "run") == good
    second = save_checkpoint(ckdir / "step-0000030", model, _cfg_dict(model), {}, {"step": 30})
    (ckdir / "latest").write_text("step-0000040")  # stale pointer to a checkpoint that never completed
    assert resolve_checkpoint(tmp_path / "run") == second
    # retrying the crashed save replaces its leftover temp dir
    third = save_checkpoint(ckdir / "step-0000020", model, _cfg_dict(model), {}, {"step": 20})
    assert not tmp.exists() and (third / MODEL_FILE).stat().st_size > 100
    with pytest.raises(FlowDPTError, match="no checkpoint found"):
        resolve_checkpoint(tmp_path / "nothing-here")


def test_a_full_disk_during_a_save_keeps_the_last_checkpoint_and_says_so(tmp_path, monkeypatch):
    import errno
    import flowdpt.training.checkpoint as ckmod
    model = tiny_model()
    ckdir = tmp_path / "run" / "checkpoints"
    good = save_checkpoint(ckdir / "step-0000010", model, _cfg_dict(model), {}, {"step": 10})

    def full_disk(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(ckmod.torch, "save", full_disk)  # the model file is written, the state file fails
    with pytest.raises(FlowDPTError, match=r"could not write checkpoint step-0000020 \(.*No space left on device\); "
                                           r"nothing of it was kept and the last complete checkpoint, "
                                           r"step-0000010, is intact"):
        save_checkpoint(ckdir / "step-0000020", model, _cfg_dict(model), {}, {"step": 20})
    assert sorted(p.name for p in ckdir.iterdir()) == ["latest", "step-0000010"]
    assert resolve_checkpoint(tmp_path / "run") == good and load_checkpoint(good)[3] == good


def test_trained_checkpoint_metadata_and_config(tiny_run, collected):
    ck = tiny_run.ckpt
    assert ck.parent == tiny_run.out / "checkpoints" and ck.name == "step-0000030"
    assert resolve_checkpoint(tiny_run.out) == ck
    # keep_checkpoints=2: the older ones were pruned
    assert sorted(p.name for p in ck.parent.iterdir() if p.is_dir()) == ["step-0000020", "step-0000030"]
    cfg = json.loads((ck / CONFIG_FILE).read_text())
    assert cfg["model_type"] == "FMDPT" and cfg["steps"] == 30
    from flowdpt.tasks import get_task
    lqr = get_task("linear-lqr/sys-000")
    assert cfg["model"]["groups"] == {"linear-lqr": [lqr.obs_dim, lqr.action_dim], "point-goal": [2, 2]}
    meta = json.loads((ck / META_FILE).read_text())
    assert set(meta) == set(collected.tasks)  # train and held-out tasks: evaluation needs them all
    for name, m in meta.items():
        task = get_task(name)
        assert m["group_name"] == task.group and m["split"] == task.split
        assert m["observation_shape"] == {"proprio": [task.obs_dim]} and m["action_dim"] == task.action_dim
        assert m["reward_scale"] == pytest.approx(task.reward_scale)
        assert len(m["obs_mean"]) == len(m["obs_std"]) == task.obs_dim
        assert all(s > 0 for s in m["obs_std"])
        assert m["random_score"] < m["demonstrator_score"]
    assert meta["point-goal/angle-004.5"]["split"] == "test"
    # metrics.jsonl: one row per log_every=5 steps, with the fields the issue asks for
    rows = [json.loads(x) for x in (tiny_run.out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [5, 10, 15, 20, 25, 30]
    assert all(r["tokens_per_s"] > 0 and math.isfinite(r["loss"]) and r["lr"] >= 0 for r in rows)
    assert rows[0]["lr"] > 0 and rows[-1]["loss"] < rows[0]["loss"]
    # the context-use curve: per group, the loss from the query-only position to the full context
    groups = {m["group_name"] for m in meta.values() if m["split"] == "train"}
    for r in rows:
        assert set(r["context_curve"]) <= groups and r["context_curve"]
        for curve in r["context_curve"].values():
            assert next(iter(curve)) == "0" and all(math.isfinite(v) and v >= 0 for v in curve.values())


# ------------------------------------------------------------------------------------------ exact resume
def test_resume_continues_exactly(collected, tmp_path):
    """Train N steps uninterrupted vs N/2 then resume to N: the same losses after the resume point and
    bit-identical final weights. N/2 falls mid-epoch so the data order, flow noise and optimizer must all
    be restored, not just re-seeded."""
    N = 8
    kw = dict(steps=N, save_every=N // 2, log_every=1, keep_checkpoints=3)
    full = tiny_train_config(collected.root, tmp_path / "full", **kw)
    Trainer(full, progress=False).train()
    # the interrupted run: what a run stopped after N/2 steps leaves behind is its step-N/2 checkpoint
    half_dir = tmp_path / "resumed"
    (half_dir / "checkpoints").mkdir(parents=True)
    shutil.copytree(tmp_path / "full" / "checkpoints" / f"step-{N // 2:07d}",
                    half_dir / "checkpoints" / f"step-{N // 2:07d}")
    (half_dir / "checkpoints" / "latest").write_text(f"step-{N // 2:07d}")
    tr = Trainer(tiny_train_config(collected.root, half_dir, **kw), resume=True, progress=False)
    assert tr.step == N // 2
    assert len(tr.batch_sampler) > N  # the resume point is mid-epoch
    tr.train()
    rows_full = [json.loads(x) for x in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    rows_res = [json.loads(x) for x in (half_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows_res] == list(range(N // 2 + 1, N + 1))
    after = [r for r in rows_full if r["step"] > N // 2]
    for a, b in zip(after, rows_res):
        for k in ("loss", "loss_query_only", "loss_last", "lr", "grad_norm"):
            assert a[k] == b[k], (a["step"], k, a[k], b[k])
    w_full = load_file(tmp_path / "full" / "checkpoints" / f"step-{N:07d}" / MODEL_FILE)
    w_res = load_file(half_dir / "checkpoints" / f"step-{N:07d}" / MODEL_FILE)
    assert w_full.keys() == w_res.keys() and all(torch.equal(w_full[k], w_res[k]) for k in w_full)
    # and training moved the weights (the comparison is not between two untouched models)
    w_half = load_file(half_dir / "checkpoints" / f"step-{N // 2:07d}" / MODEL_FILE)
    assert any(not torch.equal(w_half[k], w_res[k]) for k in w_res)


class _Payload:
    """A pickle that runs code when unpickled: it would create the file named in its argument."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (Path.touch, (Path(self.path),))


def test_a_training_state_that_would_run_code_is_refused_not_executed(collected, tmp_path):
    from flowdpt.training.checkpoint import STATE_FILE
    run = tmp_path / "run"
    Trainer(tiny_train_config(collected.root, run, steps=2, save_every=0), progress=False).train()
    ck = run / "checkpoints" / "step-0000002"
    state = torch.load(ck / STATE_FILE, weights_only=True)  # what flowdpt writes loads without pickle
    assert set(state) == {"optimizer", "scheduler", "step", "rng"}
    marker = tmp_path / "pwned"
    torch.save({"step": 2, "evil": _Payload(marker)}, ck / STATE_FILE)
    with pytest.raises(FlowDPTError, match=r"training_state.pt: contents differ from the sha256"):
        Trainer(tiny_train_config(collected.root, run, steps=4), resume=True, progress=False)
    # an attacker who also rewrites config.json's checksums still gets no code run
    from flowdpt.data.format import file_sha256
    cfg = json.loads((ck / "config.json").read_text())
    cfg["checksums"][STATE_FILE] = file_sha256(ck / STATE_FILE)
    (ck / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(FlowDPTError, match=r"training_state.*refused rather than unpickled"):
        Trainer(tiny_train_config(collected.root, run, steps=4), resume=True, progress=False)
    assert not marker.exists()


def test_demonstrator_weights_that_would_unpickle_are_refused(tmp_path):
    import numpy as np
    from flowdpt.tasks.actor import NumpyActor
    path = tmp_path / "actor.npz"
    marker = tmp_path / "pwned"
    np.savez(path, w0=np.zeros((2, 2)), evil=np.array([_Payload(marker)], dtype=object))
    with pytest.raises(FlowDPTError, match=r"actor.npz: demonstrator weights must be plain numeric arrays"):
        NumpyActor.load(path)
    assert not marker.exists()


def test_resume_without_checkpoint_starts_from_scratch(collected, tmp_path, capsys):
    tr = Trainer(tiny_train_config(collected.root, tmp_path / "fresh", steps=2), resume=True, progress=False)
    assert tr.step == 0
    assert "no checkpoint" in capsys.readouterr().out


def test_trainer_rejects_a_batch_larger_than_an_epoch(collected, tmp_path):
    with pytest.raises(ValueError, match="batch_size"):
        Trainer(tiny_train_config(collected.root, tmp_path / "x", batch_size=4, data={"samples_per_epoch": 3}),
                progress=False)


def test_context_curve_pools_positions_per_group():
    import torch
    from flowdpt.training.context_curve import ContextCurve, buckets, context_gain
    assert buckets(9) == [(0, 1), (1, 2), (2, 4), (4, 8), (8, 9)]
    c = ContextCurve()
    per_pos = torch.stack([torch.arange(9.0), torch.arange(9.0) * 2, torch.full((9,), 5.0)])
    c.add(["a", "b"], [2, 1], per_pos)  # rows 0-1 are group a, row 2 is group b
    out = c.flush()
    assert list(out["a"]) == ["0", "1", "2-3", "4-7", "8"]
    assert out["a"]["0"] == 0.0 and out["a"]["2-3"] == pytest.approx(1.5 * 2.5)  # mean of 1.5*[2, 3]
    assert out["b"] == {k: 5.0 for k in out["b"]}
    assert context_gain(out["a"]) == pytest.approx(-12.0) and context_gain(out["b"]) == 0.0
    assert c.flush() == {}  # a flush starts a new interval


def test_distinct_queries_train_the_cached_layout_and_are_refused_by_the_paper_one(collected, tmp_path):
    """data.distinct_queries feeds the cached model one query state per copy; the paper layout has one query
    slot, so asking for it there is an error that names both settings."""
    cfg = tiny_train_config(collected.root, tmp_path / "multi", steps=3, save_every=0,
                            data={"distinct_queries": True, "independent_query": 0.5})
    cfg.model.layout, cfg.model.cached_queries = "cached", 4
    tr = Trainer(cfg, progress=False)
    item = tr.dataset[0]
    assert item["query_observation"].ndim == 2 and item["query_observation"].shape[0] == 4
    tr.train()
    paper = tiny_train_config(collected.root, tmp_path / "paper", steps=3, data={"distinct_queries": True})
    with pytest.raises(ValueError, match="distinct_queries needs model.layout: cached"):
        Trainer(paper, progress=False)


def test_the_other_context_gain_is_logged_at_saves_and_leaves_training_draw_for_draw(collected, tmp_path,
                                                                                      monkeypatch):
    """Each save step's log row holds the model-alone context gain on training tasks, per domain; computing it
    changes no training draw (the losses and weights equal a run without it), and with its own context as the
    "other" one it is exactly 0 (the two passes share their flow noise)."""
    import flowdpt.training.context_gain as cg
    import flowdpt.training.trainer as trainer_mod
    from flowdpt.training import train
    from flowdpt.training.checkpoint import load_checkpoint
    kw = dict(steps=12, save_every=6, log_every=3)
    ck = train(tiny_train_config(collected.root, tmp_path / "with", **kw), progress=False)
    rows = [json.loads(x) for x in (tmp_path / "with" / "metrics.jsonl").read_text().splitlines()]
    gains = {r["step"]: r["other_context_gain"] for r in rows if "other_context_gain" in r}
    assert sorted(gains) == [6, 12]
    assert set(gains[12]) == {"point-goal", "linear-lqr"} and all(np.isfinite(v) for v in gains[12].values())
    with monkeypatch.context() as m:
        m.setattr(trainer_mod, "other_context_gain", lambda *a, **k: {})
        ck0 = train(tiny_train_config(collected.root, tmp_path / "without", **kw), progress=False)
    rows0 = [json.loads(x) for x in (tmp_path / "without" / "metrics.jsonl").read_text().splitlines()]
    assert [r["loss"] for r in rows] == [r["loss"] for r in rows0]
    w, w0 = load_checkpoint(ck, "cpu")[0].state_dict(), load_checkpoint(ck0, "cpu")[0].state_dict()
    assert all(torch.equal(w[k], w0[k]) for k in w)
    model, cfg = load_checkpoint(ck, "cpu")[0], tiny_train_config(collected.root, tmp_path / "with", **kw)
    from flowdpt.model import layout_class
    dataset, collate = layout_class(cfg.model.layout).training_data(cfg.model, cfg.data, split="train", seed=3)
    monkeypatch.setattr(cg, "other_task_index", lambda tasks, ti: ti)
    same = cg.other_context_gain(model, dataset, collate, torch.device("cpu"), nullcontext)
    assert same and all(v == 0.0 for v in same.values())
