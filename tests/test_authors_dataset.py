"""The authors' dataset as they ship it (REFERENCE.md §2.1-2.4): their task directory paths and names, bare
per-task JSON (task_name, observation_shape, action_dim, action_type; no group, no statistics), HDF5 groups
"start-end" with inclusive ends, both of their demonstrator-action keys, and stats.json at the root. Written
here with h5py from that description; `flowdpt data check` and `flowdpt train --data` read it directly."""
from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from flowdpt.cli import main
from flowdpt.data.catalog import scan

# (path under the root, their task_name, obs_dim, act_dim, demonstrator key)
TASKS = [("DPTDataset/mujoco/hopper_v4", "Hopper-v4", 11, 3, "expert_action"),
         ("jat/metaworld_fix_goal2/assembly-v2", "assembly-v2", 39, 4, "demonstrator_actions")]


def write_authors_dataset(root: Path, rng: np.random.Generator, with_stats: bool = True) -> dict:
    stats = {}
    for rel, name, o, a, demo in TASKS:
        d = root / rel
        d.mkdir(parents=True)
        (d / f"{d.name}.json").write_text(json.dumps({"task_name": name, "observation_shape": {"proprio": [o]},
                                                       "action_dim": a, "action_type": "continuous"}))
        allobs = []
        for fi in range(2):
            n, ep = 90, 30
            obs = rng.normal(3.0, 2.0, size=(n, o)).astype(np.float32)
            allobs.append(obs)
            with h5py.File(d / f"history_{fi}.h5", "w") as f:
                for start in range(0, n, 40):  # groups of 40 steps, the last one shorter; `end` inclusive
                    end = min(start + 40, n) - 1
                    g = f.create_group(f"{start}-{end}")
                    sl = slice(start, end + 1)
                    g["proprio_observation"] = obs[sl]
                    g["action"] = rng.uniform(-1, 1, size=(end + 1 - start, a)).astype(np.float32)
                    g["reward"] = rng.normal(size=end + 1 - start).astype(np.float32)
                    g["step_num"] = (np.arange(start, end + 1) % ep).astype(np.int32)
                    g[demo] = rng.uniform(-1, 1, size=(end + 1 - start, a)).astype(np.float32)
        # their compute_stats: every row of every file, ddof=1; shifted so that using them is visible
        x = np.concatenate(allobs).astype(np.float64)
        stats[name] = {"obs_mean": (x.mean(0) + 0.5).tolist(), "obs_std": (x.std(0, ddof=1) * 2).tolist(),
                       "acs_mean": [0.0] * a, "acs_std": [1.0] * a}
    if with_stats:
        (root / "stats.json").write_text(json.dumps(stats))
    return stats


def test_scan_uses_their_names_catalog_groups_and_stats_json(tmp_path):
    root = tmp_path / "data"
    stats = write_authors_dataset(root, np.random.default_rng(0))
    tasks = {t.name: t for t in scan(root, use_cache=False)}
    assert sorted(tasks) == ["Hopper-v4", "assembly-v2"]
    hop, asm = tasks["Hopper-v4"], tasks["assembly-v2"]
    assert (hop.group, hop.split, hop.reward_scale, hop.episode_sparsity) == ("hopper_v4", "train", 0.1, 5.0)
    assert (asm.group, asm.obs_dim, asm.action_dim) == ("metaworld", 39, 4)
    assert hop.transitions == 180 and hop.episodes == 6
    assert np.allclose(hop.obs_mean, stats["Hopper-v4"]["obs_mean"])
    assert np.allclose(asm.obs_std, stats["assembly-v2"]["obs_std"])
    (root / "stats.json").unlink()  # without it: the same statistics computed from the files
    hop2 = {t.name: t for t in scan(root, use_cache=False)}["Hopper-v4"]
    assert np.allclose(hop2.obs_mean + 0.5, stats["Hopper-v4"]["obs_mean"])


def test_cli_check_and_train_on_their_layout(tmp_path, capsys):
    root = tmp_path / "data"
    stats = write_authors_dataset(root, np.random.default_rng(1))
    assert main(["data", "check", str(root)]) == 0
    out = tmp_path / "run"
    assert main(["train", "--data", str(root), "--out", str(out), "--preset", "tiny", "--steps", "2",
                 "--batch-size", "2", "--context-len", "8", "--device", "cpu", "--no-progress"]) == 0
    ck = sorted((out / "checkpoints").glob("step-*"))[-1]
    meta = json.loads((ck / "metadata.json").read_text())
    assert np.allclose(meta["Hopper-v4"]["obs_mean"], stats["Hopper-v4"]["obs_mean"])
    assert meta["assembly-v2"]["group_name"] == "metaworld"


def test_damaged_stats_json_is_one_error(tmp_path, capsys):
    root = tmp_path / "data"
    write_authors_dataset(root, np.random.default_rng(2))
    s = json.loads((root / "stats.json").read_text())
    s["Hopper-v4"]["obs_mean"] = s["Hopper-v4"]["obs_mean"][:5]
    (root / "stats.json").write_text(json.dumps(s))
    assert main(["data", "check", str(root)]) != 0
    cap = capsys.readouterr()
    assert "stats.json: task 'Hopper-v4': obs_mean/obs_std have 5/11 entries" in cap.out + cap.err
