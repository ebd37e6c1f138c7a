"""The HDF5 history format: what flowdpt writes, and reading the authors' layout written by hand with h5py."""
import json

import h5py
import numpy as np
import pytest

from flowdpt.data import catalog
from flowdpt.data.catalog import index_file, load_task_dir, scan
from flowdpt.data.format import (DEMO_KEYS, GROUP_SIZE, metadata_path, read_history, read_layout,
                                 write_history)
from flowdpt.errors import DatasetError

from conftest import encode, episode_steps, write_authors_file


def _arrays(n, od=3, ad=2, seed=0):
    rng = np.random.default_rng(seed)
    return encode(1, 0, n, od, ad, episode_steps(n, rng), rng)


# ------------------------------------------------------------------------------------------ what we write
def test_write_history_layout_keys_dtypes_and_roundtrip(tmp_path):
    n = 25_000
    a = _arrays(n)
    p = tmp_path / "h.h5"
    write_history(p, a["observation"], a["action"].astype(np.float64), a["reward"], a["step_num"],
                  a["demonstrator_action"], attrs={"task_name": "x"})
    assert not list(tmp_path.glob("*.partial")), "the atomic write left its temp file behind"
    with h5py.File(p, "r") as f:
        assert sorted(f.keys(), key=lambda g: int(g.split("-")[0])) == ["0-9999", "10000-19999", "20000-24999"]
        assert f.attrs["task_name"] == "x"
        for g in f.keys():
            grp = f[g]
            s, e = map(int, g.split("-"))
            assert set(grp.keys()) == {"proprio_observation", "action", "reward", "step_num", "demonstrator_action"}
            assert grp["proprio_observation"].shape == (e - s + 1, 3)  # end inclusive, <= 10,000 rows
            assert grp["proprio_observation"].shape[0] <= GROUP_SIZE
            assert grp["proprio_observation"].dtype == np.float32
            assert grp["action"].dtype == np.float32
            assert grp["reward"].dtype == np.float32 and grp["reward"].shape == (e - s + 1,)
            assert grp["step_num"].dtype == np.int32
            assert grp["demonstrator_action"].dtype == np.float32
            np.testing.assert_array_equal(grp["proprio_observation"][()], a["observation"][s:e + 1])
    h = read_history(p)
    for k in ("observation", "action", "reward", "step_num", "demonstrator_action"):
        np.testing.assert_array_equal(h[k], a[k].astype(h[k].dtype), err_msg=k)
    lay = read_layout(h5py.File(p, "r"))
    assert lay.length == n and lay.obs_dim == 3 and lay.action_dim == 2 and lay.demo_key == "demonstrator_action"


def test_write_history_rejects_mismatched_lengths(tmp_path):
    a = _arrays(50)
    with pytest.raises(DatasetError, match=r"reward.*49 rows"):
        write_history(tmp_path / "bad.h5", a["observation"], a["action"], a["reward"][:49], a["step_num"],
                      a["demonstrator_action"])
    assert not (tmp_path / "bad.h5").exists()


def test_metadata_path_is_dirname_json(tmp_path):
    assert metadata_path(tmp_path / "hopper_v4") == tmp_path / "hopper_v4" / "hopper_v4.json"


# ------------------------------------------------------------------------------- the authors' layout by hand
def test_handmade_files_read_back_exactly(handmade):
    seen_keys = set()
    for t in handmade.tasks.values():
        for f in t.files:
            h = read_history(f["path"])
            for k in ("observation", "action", "reward", "step_num", "demonstrator_action"):
                np.testing.assert_array_equal(h[k], f[k].astype(h[k].dtype), err_msg=f"{f['path']} {k}")
            with h5py.File(f["path"], "r") as hf:
                lay = read_layout(hf)
                assert lay.groups == f["groups"]  # numeric order, not HDF5's alphabetical key order
                assert lay.demo_key == f["demo_key"]
                assert lay.length == len(f["observation"])
            seen_keys.add(f["demo_key"])
    assert seen_keys == {"demonstrator_actions", "expert_action"}
    hop = handmade.tasks["Hopper-v4"].files[0]
    assert hop["groups"][-1] == "1280-1299"  # a short last group
    with h5py.File(hop["path"], "r") as hf:
        assert list(hf.keys()) != hop["groups"], "alphabetical and numeric order should differ in this file"


def test_handmade_index_episodes_uneven(handmade):
    for t in handmade.tasks.values():
        for f in t.files:
            fi, od, ad = index_file(f["path"], use_cache=False)
            starts = np.flatnonzero(f["step_num"] == 0)
            np.testing.assert_array_equal(fi.ep_starts, starts)
            np.testing.assert_array_equal(fi.ep_stops, np.append(starts[1:], len(f["step_num"])))
            assert (od, ad) == (t.obs_dim, t.act_dim)
            if fi.length >= 100:
                lens = fi.ep_stops - fi.ep_starts
                assert len(set(lens.tolist())) > 3, "episodes should be of uneven length"


def test_handmade_metadata_from_catalog_and_json(handmade):
    tasks = {t.name: t for t in scan(handmade.root, use_cache=False)}
    assert set(tasks) == set(handmade.tasks)
    hop = tasks["Hopper-v4"]  # bare JSON: group, split, reward_scale, sparsity come from the authors' table
    assert (hop.group, hop.domain, hop.split) == ("hopper_v4", "mujoco", "train")
    assert hop.reward_scale == pytest.approx(0.1) and hop.episode_sparsity == pytest.approx(5.0)
    assert (hop.obs_dim, hop.action_dim, len(hop.files)) == (11, 3, 2)
    assert hop.transitions == 2000
    b, c, d = tasks["handmade/task-b"], tasks["handmade/task-c"], tasks["handmade/task-d"]
    assert b.group == c.group == d.group == "hand"
    assert b.domain == "handmade"  # not in the catalog: the parent directory names the domain
    assert (b.split, c.split, d.split) == ("train", "train", "test")
    assert (b.reward_scale, c.reward_scale) == (1.0, 2.5)
    assert b.episode_sparsity == 1.0
    # per-task observation statistics over every row of every file, ddof=1 (as the authors' compute_stats)
    for name, td in tasks.items():
        x = handmade.tasks[name].all_obs()
        np.testing.assert_allclose(td.obs_mean, x.mean(0), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(td.obs_std, x.std(0, ddof=1), rtol=1e-9, atol=1e-12)
    assert sum(td.episodes for td in tasks.values()) == sum(
        int((f["step_num"] == 0).sum()) for t in handmade.tasks.values() for f in t.files)


def test_group_without_name_and_unknown_task_is_an_error(tmp_path):
    d = tmp_path / "orphan"
    d.mkdir()
    a = _arrays(40)
    write_authors_file(d / "x.h5", {"proprio_observation": a["observation"], "action": a["action"],
                                    "reward": a["reward"], "step_num": a["step_num"],
                                    "demonstrator_action": a["demonstrator_action"]}, 16, "demonstrator_actions")
    (d / "orphan.json").write_text(json.dumps({"task_name": "nobody/knows", "observation_shape": {"proprio": [3]},
                                               "action_dim": 2, "action_type": "continuous"}))
    with pytest.raises(DatasetError, match=r"nobody/knows.*group_name"):
        load_task_dir(d, use_cache=False)


# ------------------------------------------------------------------------------------------ bad layouts
def _write_raw(path, groups):
    with h5py.File(path, "w") as f:
        for name, arrays in groups.items():
            g = f.create_group(name)
            for k, v in arrays.items():
                g.create_dataset(k, data=v)


def _group(a, s, e, demo_key="demonstrator_actions", **override):
    out = {"proprio_observation": a["observation"][s:e], "action": a["action"][s:e], "reward": a["reward"][s:e],
           "step_num": a["step_num"][s:e], demo_key: a["demonstrator_action"][s:e]}
    out.update(override)
    return out


def test_end_is_inclusive(tmp_path):
    a = _arrays(100)
    p = tmp_path / "excl.h5"
    _write_raw(p, {"0-50": _group(a, 0, 50), "50-100": _group(a, 50, 100)})  # written as if end were exclusive
    with pytest.raises(DatasetError, match=r"excl\.h5.*'0-50'.*50 rows.*says 51"):
        read_layout(h5py.File(p, "r"), str(p))


def test_bad_layouts_name_file_and_fault(tmp_path):
    a = _arrays(100)
    cases = {
        "gap.h5": ({"0-49": _group(a, 0, 50), "60-99": _group(a, 60, 100)}, r"gap\.h5.*'60-99' starts at 60, expected 50"),
        "name.h5": ({"first": _group(a, 0, 100)}, r"name\.h5.*'first' is not named 'start-end'"),
        "nodemo.h5": ({"0-99": {k: v for k, v in _group(a, 0, 100).items() if k != "demonstrator_actions"}},
                      r"nodemo\.h5.*no demonstrator action.*expert_action"),
        "noreward.h5": ({"0-99": {k: v for k, v in _group(a, 0, 100).items() if k != "reward"}},
                        r"noreward\.h5.*no 'reward'"),
        "short.h5": ({"0-99": _group(a, 0, 100, action=a["action"][:97])}, r"short\.h5.*'action' has 97 rows"),
        "mixed.h5": ({"0-49": _group(a, 0, 50), "50-99": _group(a, 50, 100, demo_key="expert_action")},
                     r"mixed\.h5.*'50-99'.*'expert_action'.*'demonstrator_actions'"),
    }
    for fname, (groups, pattern) in cases.items():
        p = tmp_path / fname
        _write_raw(p, groups)
        with pytest.raises(DatasetError, match=pattern):
            read_layout(h5py.File(p, "r"), str(p))
    assert set(DEMO_KEYS) == {"demonstrator_action", "demonstrator_actions", "expert_action"}


def test_history_must_start_at_episode_start(tmp_path):
    a = _arrays(60)
    p = tmp_path / "mid.h5"
    _write_raw(p, {"0-59": _group(a, 0, 60, step_num=(a["step_num"] + 1).astype(np.int32))})
    with pytest.raises(DatasetError, match=r"mid\.h5.*step_num\[0\] == 0"):
        read_history(p)


# ----------------------------------------------------------------------------------------- index cache
def test_index_cache_lives_in_flowdpt_cache_and_tracks_changes(tmp_path, flowdpt_cache):
    a = _arrays(300, seed=3)
    p = tmp_path / "c.h5"
    write_history(p, a["observation"], a["action"], a["reward"], a["step_num"], a["demonstrator_action"])
    assert catalog.cache_dir() == flowdpt_cache
    before = set((flowdpt_cache / "index").glob("*.npz")) if (flowdpt_cache / "index").exists() else set()
    cold, _, _ = index_file(p, use_cache=True)
    made = set((flowdpt_cache / "index").glob("*.npz")) - before
    assert len(made) == 1, "the first index of a file should write one cache entry under $FLOWDPT_CACHE"
    warm, od, ad = index_file(p, use_cache=True)
    np.testing.assert_array_equal(cold.ep_starts, warm.ep_starts)
    assert (warm.length, od, ad) == (300, 3, 2)
    # rewrite the file with other episodes: the cache must not serve the stale index
    b = _arrays(400, seed=4)
    write_history(p, b["observation"], b["action"], b["reward"], b["step_num"], b["demonstrator_action"])
    fresh, _, _ = index_file(p, use_cache=True)
    assert fresh.length == 400
    np.testing.assert_array_equal(fresh.ep_starts, np.flatnonzero(b["step_num"] == 0))
