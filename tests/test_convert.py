"""The converter between the authors' checkpoint and ours (flowdpt/interop/authors.py).

The authors' side is built here from REFERENCE.md alone: a random state dict in their key layout (§8), their
config.json field names (§1.2) and metadata.json (§2.5), and an independent implementation of their forward
pass (their token layout [BOS, query, (s_i, a_i, r_i)...], per-task z-scored observations with eps 1e-6,
reward x reward_scale, causal attention with per-head QK LayerNorm written out by hand, and the flow ODE
integrated at every position with Heun on t_k = k/32, keeping the last). Our Agent must act as that does.
"""
from __future__ import annotations

import json
import math
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file

from flowdpt.cli import main
from flowdpt.errors import FlowDPTError
from flowdpt.inference import Agent
from flowdpt.interop import from_authors, layout_warning, to_authors

D_OBS, D_ACT, D_REW, HID, DEPTH, HEADS, FF, CTX = 15, 15, 2, 32, 2, 4, 64, 7  # their context_len 7 -> ours 6
GROUPS = {"alpha": (3, 2), "beta.v4": (5, 1)}  # a '.' in a group name: its ModuleDict key is beta_v4
SEG = {"alpha": "alpha", "beta.v4": "beta_v4"}
TASKS = {"task-a": ("alpha", 0.5), "task-b": ("beta.v4", 2.0)}


# --------------------------------------------------------------------------- the authors' files, from §8
def authors_state_dict(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    sd: dict[str, torch.Tensor] = {}

    def lin(key, n_out, n_in):
        sd[key + ".weight"] = torch.randn(n_out, n_in, generator=g) / math.sqrt(n_in)
        sd[key + ".bias"] = 0.1 * torch.randn(n_out, generator=g)

    def ln(key, n):
        sd[key + ".weight"] = 1 + 0.1 * torch.randn(n, generator=g)
        sd[key + ".bias"] = 0.1 * torch.randn(n, generator=g)

    for name, (o, a) in GROUPS.items():
        s = SEG[name]
        for kind, d_in, d_out in (("obs_encoders", o, D_OBS), ("acs_encoders", a, D_ACT)):
            p = f"encoder.{kind}.{s}.layers"
            lin(f"{p}.0", d_out, d_in), ln(f"{p}.2", d_out), lin(f"{p}.3", d_out, d_out), ln(f"{p}.5", d_out)
        lin(f"encoder.rews_encoders.{s}.layers.0", D_REW, 1)
        h = f"head.acs_decoders.{s}"
        sd[f"{h}.time_emb.freqs"] = 1.0 * (1000.0 / 1.0) ** torch.linspace(0, 1, HID // 2) \
            * (1 + 0.01 * torch.randn(HID // 2, generator=g))
        lin(f"{h}.trans_emb", HID, HID), lin(f"{h}.noise_emb", HID, a)
        lin(f"{h}.layers.1", HID, 3 * HID), lin(f"{h}.layers.3", HID, HID), lin(f"{h}.layers.5", a, HID)
    sd["encoder.prev_acs_padding"] = torch.randn(1, D_ACT, generator=g)
    sd["encoder.prev_rew_padding"] = torch.randn(1, D_REW, generator=g)
    sd["encoder.bos"] = torch.randn(1, HID, generator=g)
    for i in range(DEPTH):
        b = f"transformer.blocks.{i}"
        ln(f"{b}.norm1", HID), ln(f"{b}.norm2", HID)
        lin(f"{b}.attention.in_proj", 3 * HID, HID), lin(f"{b}.attention.out_proj", HID, HID)
        ln(f"{b}.attention.q_norm", HID // HEADS), ln(f"{b}.attention.k_norm", HID // HEADS)
        lin(f"{b}.mlp.fc", FF, HID), lin(f"{b}.mlp.proj", HID, FF)
    ln("transformer.ln_f", HID)
    return sd


def authors_config() -> dict:
    """Their config.json: asdict(TrainConfig) + model_type (§2.5), with the §1.2 field names."""
    return {"context_len": CTX, "trajectory_sparsity": 800, "observation_emb_dim": D_OBS, "action_emb_dim": D_ACT,
            "reward_emb_dim": D_REW, "hidden_dim": HID, "transformer_depth": DEPTH, "transformer_heads": HEADS,
            "intermediate_size": FF, "attn_dropout": 0.0, "residual_dropout": 0.0, "normalize_qk": True,
            "bias": True, "parallel_residual": False, "shared_attention_norm": False, "norm_class": "LayerNorm",
            "mlp_class": "GptNeoxMLP", "norm_obs": True, "norm_acs": False, "add_bos": True, "lr": 5e-5,
            "dataset_config_paths": ["vintix/data/configs/x.yaml"], "model_type": "FMDPT"}


def authors_metadata(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    out = {}
    for t, (grp, scale) in TASKS.items():
        o, a = GROUPS[grp]
        out[t] = {"observation_shape": {"proprio": [o]}, "action_dim": a, "action_type": "continuous",
                  "group_name": grp, "reward_scale": scale, "obs_mean": rng.normal(size=o).tolist(),
                  "obs_std": (0.5 + rng.random(o)).tolist(), "acs_mean": [0.0] * a, "acs_std": [1.0] * a}
    return out


def write_authors(d: Path, sd=None, config=None, metadata=None) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    torch.save(authors_state_dict() if sd is None else sd, d / "model.pth")
    (d / "config.json").write_text(json.dumps(authors_config() if config is None else config))
    (d / "metadata.json").write_text(json.dumps(authors_metadata() if metadata is None else metadata))
    return d


# ----------------------------------------------------------------- the authors' forward pass, from §1.5/§8
class AuthorsModel:
    def __init__(self, sd, metadata):
        self.sd, self.meta = {k: v.double() for k, v in sd.items()}, metadata

    def _lin(self, x, key):
        return x @ self.sd[key + ".weight"].T + self.sd[key + ".bias"]

    def _ln(self, x, key):
        mu = x.mean(-1, keepdim=True)
        var = ((x - mu) ** 2).mean(-1, keepdim=True)
        return (x - mu) / torch.sqrt(var + 1e-5) * self.sd[key + ".weight"] + self.sd[key + ".bias"]

    @staticmethod
    def _leaky(x):
        return torch.where(x >= 0, x, 0.01 * x)

    def _enc(self, x, key):
        x = self._ln(self._leaky(self._lin(x, key + ".layers.0")), key + ".layers.2")
        return self._ln(self._leaky(self._lin(x, key + ".layers.3")), key + ".layers.5")

    def _attention(self, x, b):
        T = x.shape[0]
        hd = HID // HEADS
        qkv = self._lin(x, f"{b}.in_proj").view(T, 3, HEADS, hd)  # index = which*HID + head*hd + d
        q, k, v = self._ln(qkv[:, 0], f"{b}.q_norm"), self._ln(qkv[:, 1], f"{b}.k_norm"), qkv[:, 2]
        scores = torch.einsum("thd,shd->hts", q, k) / math.sqrt(hd)
        scores = scores.masked_fill(torch.ones(T, T, dtype=torch.bool).triu(1), float("-inf"))
        y = torch.einsum("hts,shd->thd", torch.softmax(scores, -1), v).reshape(T, HID)
        return self._lin(y, f"{b}.out_proj")

    def action(self, task, ctx_obs, ctx_act, ctx_rew, query, noise_last, steps=32):
        m = self.meta[task]
        s = SEG[m["group_name"]]
        mean = torch.tensor(m["obs_mean"], dtype=torch.float64)
        std = torch.tensor(m["obs_std"], dtype=torch.float64)
        norm = lambda o: (torch.as_tensor(np.asarray(o), dtype=torch.float64).reshape(-1, len(mean)) - mean) / (std + 1e-6)  # noqa: E731
        q = self._enc(norm(query), f"encoder.obs_encoders.{s}")
        toks = [self.sd["encoder.bos"], torch.cat([q, torch.zeros(1, D_ACT + D_REW, dtype=torch.float64)], -1)]
        if len(ctx_obs):
            r = torch.as_tensor(np.asarray(ctx_rew), dtype=torch.float64).reshape(-1, 1) * m["reward_scale"]
            toks.append(torch.cat([self._enc(norm(ctx_obs), f"encoder.obs_encoders.{s}"),
                                   self._enc(torch.as_tensor(np.asarray(ctx_act), dtype=torch.float64),
                                             f"encoder.acs_encoders.{s}"),
                                   self._leaky(self._lin(r, f"encoder.rews_encoders.{s}.layers.0"))], -1))
        x = torch.cat(toks, 0)
        for i in range(DEPTH):
            b = f"transformer.blocks.{i}"
            x = x + self._attention(self._ln(x, f"{b}.norm1"), f"{b}.attention")
            h2 = self._ln(x, f"{b}.norm2")
            x = x + self._lin(F.gelu(self._lin(h2, f"{b}.mlp.fc")), f"{b}.mlp.proj")
        h = self._ln(x, "transformer.ln_f")[1:]  # BOS output dropped: the query and every context prefix
        hp = f"head.acs_decoders.{s}"

        def field(xt, t):
            tf = t * self.sd[f"{hp}.time_emb.freqs"]
            z = torch.cat([self._lin(h, f"{hp}.trans_emb"), self._lin(xt, f"{hp}.noise_emb"),
                           torch.sin(tf), torch.cos(tf)], -1)
            z = self._leaky(self._lin(self._leaky(z), f"{hp}.layers.1"))
            z = self._leaky(self._lin(z, f"{hp}.layers.3"))
            return self._lin(z, f"{hp}.layers.5")

        # every position decodes (their FMDecoder); the others' noise is arbitrary, the last row is ours
        g = torch.Generator().manual_seed(123)
        xt = torch.randn(h.shape[0], len(noise_last), generator=g, dtype=torch.float64)
        xt[-1] = torch.as_tensor(noise_last, dtype=torch.float64)
        dt = 1.0 / steps
        for k in range(steps):
            t0 = torch.full((h.shape[0], 1), k / steps, dtype=torch.float64)
            t1 = torch.full((h.shape[0], 1), (k + 1) / steps, dtype=torch.float64)
            k1 = field(xt, t0)
            k2 = field(xt + dt * k1, t1)
            xt = xt + dt / 2 * (k1 + k2)
        return xt[-1].numpy()


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    root = tmp_path_factory.mktemp("convert")
    src = write_authors(root / "authors")
    report = from_authors(src, root / "ours")
    return root, src, report


def test_report_names_unused_and_groups(converted):
    root, _, report = converted
    assert report.unused == ["encoder.prev_acs_padding", "encoder.prev_rew_padding"]
    assert report.groups == {"alpha": "alpha", "beta.v4": "beta.v4"}
    cfg = json.loads((root / "ours" / "config.json").read_text())
    assert cfg["model"]["context_len"] == CTX - 1 and cfg["model"]["groups"] == {"alpha": [3, 2], "beta.v4": [5, 1]}
    keys = load_file(root / "ours" / "model.safetensors")
    assert "head.acs_decoders.beta_v4.layers.5.weight" in keys and "encoder.prev_acs_padding" not in keys
    assert any("prev_rew_padding" in line for line in report.lines())


def test_online_matches_authors_forward(converted):
    root, _, _ = converted
    ref = AuthorsModel(authors_state_dict(), authors_metadata())
    agent = Agent.load(root / "ours", device="cpu")
    rng = np.random.default_rng(1)
    worst = 0.0
    for task in TASKS:
        o, a = GROUPS[TASKS[task][0]]
        agent.reset(task)
        obs_b, act_b, rew_b = [], [], []
        for _ in range(CTX + 2):  # past the context limit: the FIFO drops the oldest transition
            obs = rng.normal(size=o).astype(np.float32) * 2 + 1
            noise = rng.normal(size=(1, a)).astype(np.float32)
            ours = agent.act(obs, noise=noise)
            L = CTX - 1
            theirs = ref.action(task, obs_b[-L:], act_b[-L:], rew_b[-L:], obs, noise[0])
            worst = max(worst, float(np.abs(ours - theirs).max()))
            r = float(rng.normal())
            agent.observe([r])
            obs_b.append(obs), act_b.append(ours.copy()), rew_b.append(r)
    assert worst <= 1e-5, worst


def test_offline_matches_authors_forward(converted):
    root, _, _ = converted
    ref = AuthorsModel(authors_state_dict(), authors_metadata())
    agent = Agent.load(root / "ours", device="cpu")
    rng = np.random.default_rng(2)
    worst = 0.0
    for task in TASKS:
        o, a = GROUPS[TASKS[task][0]]
        n = CTX + 3  # a prompt longer than the context: its last ones are kept
        prompt = {"observations": rng.normal(size=(n, o)).astype(np.float32),
                  "actions": rng.normal(size=(n, a)).astype(np.float32),
                  "rewards": rng.normal(size=n).astype(np.float32)}
        agent.reset(task, prompt=prompt)
        L = CTX - 1
        for _ in range(3):
            obs = rng.normal(size=o).astype(np.float32)
            noise = rng.normal(size=(1, a)).astype(np.float32)
            ours = agent.act(obs, noise=noise)
            theirs = ref.action(task, prompt["observations"][-L:], prompt["actions"][-L:], prompt["rewards"][-L:],
                                obs, noise[0])
            worst = max(worst, float(np.abs(ours - theirs).max()))
            agent.observe([0.0])
    assert worst <= 1e-5, worst


def test_round_trip_authors_ours_authors_is_bit_exact(converted, tmp_path):
    root, src, _ = converted
    to_authors(root / "ours", tmp_path / "back")
    a = torch.load(src / "model.pth", weights_only=True)
    b = torch.load(tmp_path / "back" / "model.pth", weights_only=True)
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), k
    assert json.loads((tmp_path / "back" / "metadata.json").read_text()) == authors_metadata()
    assert json.loads((tmp_path / "back" / "config.json").read_text()) == authors_config()


def test_round_trip_ours_authors_ours_is_bit_exact(tmp_path):
    """A flowdpt-native checkpoint (trained-model layout, group name with '.') -> theirs -> ours."""
    from flowdpt.model import ModelConfig, build_model
    from flowdpt.training.checkpoint import save_checkpoint
    torch.manual_seed(0)
    cfg = ModelConfig(n_layers=2, n_heads=2, d_model=32, d_ff=64, obs_emb=15, act_emb=15, rew_emb=2,
                      context_len=8, groups={"point-goal": [2, 2], "g.x": [4, 3]})
    model = build_model(cfg)
    meta = {"point-goal/angle-009.0": {"group_name": "point-goal", "observation_shape": {"proprio": [2]},
                                       "action_dim": 2, "obs_mean": [0.1, -0.2], "obs_std": [1.5, 0.7],
                                       "reward_scale": 4.0, "split": "train", "random_score": 0.0,
                                       "demonstrator_score": 10.0},
            "mine": {"group_name": "g.x", "observation_shape": {"proprio": [4]}, "action_dim": 3,
                     "obs_mean": [0.0] * 4, "obs_std": [1.0] * 4, "reward_scale": 1.0, "split": "test"}}
    ck = save_checkpoint(tmp_path / "native", model, {"model": cfg.to_dict()}, meta)
    rep = to_authors(ck, tmp_path / "theirs")
    assert rep.groups == {"point-goal": "point-goal", "g_x": "g.x"}
    theirs = torch.load(tmp_path / "theirs" / "model.pth", weights_only=True)
    assert "head.acs_decoders.g_x.noise_emb.weight" in theirs and theirs["encoder.prev_acs_padding"].shape == (1, 15)
    from_authors(tmp_path / "theirs", tmp_path / "again")
    a, b = load_file(ck / "model.safetensors"), load_file(tmp_path / "again" / "model.safetensors")
    assert sorted(a) == sorted(b)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    m2 = json.loads((tmp_path / "again" / "metadata.json").read_text())
    assert m2["point-goal/angle-009.0"]["obs_std"] == [1.5, 0.7]
    assert m2["point-goal/angle-009.0"]["reward_scale"] == 4.0
    cfg2 = json.loads((tmp_path / "again" / "config.json").read_text())["model"]
    assert cfg2["context_len"] == 8 and cfg2["groups"] == {"point-goal": [2, 2], "g_x": [4, 3]}


# ---------------------------------------------------------------------------------------------- errors
def _convert_error(tmp_path, **kw) -> str:
    src = write_authors(tmp_path / "src", **kw)
    with pytest.raises(FlowDPTError) as e:
        from_authors(src, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    return str(e.value)


def test_missing_key_is_named(tmp_path):
    sd = authors_state_dict()
    del sd["transformer.blocks.1.mlp.fc.bias"]
    assert "missing key 'transformer.blocks.1.mlp.fc.bias'" in _convert_error(tmp_path, sd=sd)


def test_extra_key_is_named(tmp_path):
    sd = authors_state_dict()
    sd["head.acs_decoders.alpha.layers.7.weight"] = torch.zeros(2, 2)
    msg = _convert_error(tmp_path, sd=sd)
    assert "unknown key 'head.acs_decoders.alpha.layers.7.weight'" in msg
    sd = authors_state_dict()
    sd["encoder.obs_encoders.gamma.layers.0.weight"] = torch.zeros(D_OBS, 3)
    assert "unknown key 'encoder.obs_encoders.gamma.layers.0.weight'" in _convert_error(tmp_path / "2", sd=sd)


def test_wrong_shape_is_named(tmp_path):
    sd = authors_state_dict()
    sd["head.acs_decoders.alpha.trans_emb.weight"] = torch.zeros(HID, HID - 1)
    msg = _convert_error(tmp_path, sd=sd)
    assert "'head.acs_decoders.alpha.trans_emb.weight' has shape (32, 31)" in msg and "(32, 32)" in msg


def test_config_that_does_not_match_the_weights(tmp_path):
    assert "intermediate_size = 128 does not match the weights" in _convert_error(
        tmp_path, config={**authors_config(), "intermediate_size": 128})
    assert "transformer_depth = 3" in _convert_error(tmp_path / "2", config={**authors_config(), "transformer_depth": 3})
    meta = authors_metadata()
    meta["task-a"]["observation_shape"] = {"proprio": [4]}
    assert "'encoder.obs_encoders.alpha.layers.0.weight' has shape (15, 3)" in _convert_error(tmp_path / "3", metadata=meta)
    assert "parallel_residual = True" in _convert_error(tmp_path / "4", config={**authors_config(), "parallel_residual": True})


class _Payload:
    """A pickle that would create a file when unpickled: what weights_only must refuse."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_pickle_that_is_not_a_state_dict_is_refused(tmp_path):
    marker = tmp_path / "executed"
    src = write_authors(tmp_path / "src")
    torch.save({"encoder.bos": _Payload(str(marker))}, src / "model.pth")
    with pytest.raises(FlowDPTError, match="refused, not unpickled"):
        from_authors(src, tmp_path / "out")
    assert not marker.exists()
    with open(src / "model.pth", "wb") as f:  # a raw (non-zip) pickle too
        pickle.dump(_Payload(str(marker)), f, protocol=2)
    with pytest.raises(FlowDPTError, match="refused, not unpickled"):
        from_authors(src, tmp_path / "out")
    assert not marker.exists()
    torch.save({"state_dict": authors_state_dict(), "epoch": 3}, src / "model.pth")  # loads, but is no state dict
    with pytest.raises(FlowDPTError, match="not a plain state dict.*'state_dict' entry alone"):
        from_authors(src, tmp_path / "out")


def test_cli_error_is_one_line(tmp_path, capsys):
    sd = authors_state_dict()
    del sd["encoder.bos"]
    src = write_authors(tmp_path / "src", sd=sd)
    assert main(["convert", "from-authors", str(src), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("flowdpt: error:") and "'encoder.bos'" in err


# ------------------------------------------------------------------------------- names and the CLI path
def test_names_map_onto_the_catalog(tmp_path):
    """Their bare and v2 Meta-World names are catalog aliases; their groups map where the catalog agrees."""
    meta = {"Hopper-v4": {"observation_shape": {"proprio": [11]}, "action_dim": 3, "group_name": "hopper_v4",
                          "reward_scale": 0.1, "obs_mean": [0.0] * 11, "obs_std": [1.0] * 11},
            "assembly-v2": {"observation_shape": {"proprio": [39]}, "action_dim": 4, "group_name": "metaworld",
                            "reward_scale": 1.0, "obs_mean": [0.0] * 39, "obs_std": [1.0] * 39}}
    sd = {k: v for k, v in authors_state_dict().items() if ".alpha." not in k and ".beta_v4." not in k}
    g = torch.Generator().manual_seed(5)
    for grp, (o, a) in {"hopper_v4": (11, 3), "metaworld": (39, 4)}.items():
        for k, v in authors_state_dict().items():
            if ".alpha." in k:
                shape = list(v.shape)
                if k.endswith("obs_encoders.alpha.layers.0.weight"):
                    shape[1] = o
                elif k.endswith("acs_encoders.alpha.layers.0.weight") or k.endswith("noise_emb.weight"):
                    shape[1] = a
                elif ".layers.5." in k and "acs_decoders" in k:
                    shape[0] = a
                sd[k.replace(".alpha.", f".{grp}.")] = torch.randn(shape, generator=g)
    src = write_authors(tmp_path / "src", sd=sd, metadata=meta)
    rep = from_authors(src, tmp_path / "out")
    assert rep.tasks["Hopper-v4"] == "mujoco/Hopper-v4"
    assert rep.tasks["assembly-v2"].startswith("metaworld/assembly-v")
    assert rep.groups == {"hopper_v4": "hopper_v4", "metaworld": "metaworld"}
    m = json.loads((tmp_path / "out" / "metadata.json").read_text())
    hop = m["mujoco/Hopper-v4"]
    assert hop["random_score"] == 21.7 and hop["demonstrator_score"] == 3246 and hop["split"] == "train"
    assert hop["authors_task_name"] == "Hopper-v4"
    w = layout_warning(rep.tasks["assembly-v2"], m[rep.tasks["assembly-v2"]])
    assert w and "v3" in w and "\n" not in w


def test_cli_convert_then_eval_point_goal(tmp_path, capsys):
    """The acceptance path: `convert from-authors` on a directory in the authors' layout, then `eval` on
    flowdpt's built-in point-goal tasks."""
    tasks = ["point-goal/angle-000.0", "point-goal/angle-004.5"]
    meta = {t: {"observation_shape": {"proprio": [2]}, "action_dim": 2, "action_type": "continuous",
                "group_name": "point-goal", "reward_scale": 4.0, "obs_mean": [0.0, 0.0], "obs_std": [1.0, 1.0],
                "random_score": 0.0, "expert_score": 15.0} for t in tasks}
    sd = {}
    for k, v in authors_state_dict().items():
        if ".beta_v4." in k:
            continue
        k2 = k.replace(".alpha.", ".point-goal.")
        if k2.endswith("obs_encoders.point-goal.layers.0.weight"):
            v = torch.randn(D_OBS, 2)
        sd[k2] = v
    src = write_authors(tmp_path / "authors", sd=sd, metadata=meta)
    assert main(["convert", "from-authors", str(src), "--out", str(tmp_path / "ck")]) == 0
    assert "prev_acs_padding" in capsys.readouterr().out
    rc = main(["eval", str(tmp_path / "ck"), "--tasks", "point-goal/*", "--episodes", "1", "--seeds", "1",
               "--out", str(tmp_path / "eval")])
    assert rc == 0
    res = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert sorted(res["summary"]["overall"]["per_task"]) == tasks
    assert main(["convert", "to-authors", str(tmp_path / "ck"), "--out", str(tmp_path / "back")]) == 0
    assert sorted(json.loads((tmp_path / "back" / "metadata.json").read_text())) == tasks


def test_add_task_statistics_and_errors(converted):
    root, _, _ = converted
    agent = Agent.load(root / "ours", device="cpu")
    agent.add_task("new-b", "beta.v4", obs_mean=[0.0] * 5, obs_std=[2.0] * 5, reward_scale=3.0)
    assert agent.metadata["new-b"]["obs_std"] == [2.0] * 5 and agent.metadata["new-b"]["reward_scale"] == 3.0
    agent.add_task("new-a", "alpha")  # falls back to the group's statistics
    assert np.allclose(agent.metadata["new-a"]["obs_mean"], authors_metadata()["task-a"]["obs_mean"])
    agent.reset("new-a")
    assert agent.act(np.zeros(3, np.float32)).shape == (2,)
    with pytest.raises(FlowDPTError, match="group 'gamma' is not in this checkpoint"):
        agent.add_task("x", "gamma")
    with pytest.raises(ValueError, match="5-dimensional"):
        agent.add_task("y", "beta.v4", obs_mean=[0.0] * 3, obs_std=[1.0] * 3)
