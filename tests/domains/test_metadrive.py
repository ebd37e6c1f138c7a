"""MetaDrive adapter: the catalogue, the cheap import and the missing-suite error run everywhere; the offline
environment, its fixed maps and the demonstrators run where metadrive-simulator 0.4.3 is installed (skipped
otherwise). MetaDrive allows one engine per process, so every test closes its env."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from flowdpt.errors import FlowDPTError, MissingExtraError
from flowdpt.tasks import get_task, policy_episodes, select_tasks
from flowdpt.tasks.domains import metadrive as mdd

from conftest import assert_import_is_cheap

# the authors' table (REFERENCE.md 4.9): task -> blocks, map seed (None: none given), accident_prob, split
REFERENCE = {
    "def_S": ("SSSSSS", None, 0, "train"), "def_C_69": ("CCCCC", 69, 0, "train"),
    "def_C_859": ("CCCCC", 859, 0, "train"), "def_C_574": ("CCCCC", 574, 0, "test"),
    "def_C_85": ("CCCCC", 85, 0, "train"), "def_C_785": ("CCCCC", 785, 0, "train"),
    "def_C_520": ("CCCCC", 520, 0, "train"), "def_O_785": ("OOOOO", 785, 0, "test"),
    "def_O_291": ("OOOOO", 291, 0, "train"), "def_O_647": ("OOOOO", 647, 0, "train"),
    "def_O_971": ("OOOOO", 971, 0, "train"), "def_T_971": ("TTTTTT", 971, 0, "test"),
    "def_T_855": ("TTTTTT", 855, 0, "train"), "def_T_98": ("TTTTTT", 98, 0, "train"),
    "cones_S": ("SSSSSS", None, 1, "train"), "cones_C_69": ("CCCCC", 69, 1, "test"),
    "cones_C_859": ("CCCCC", 859, 1, "train"), "cones_C_574": ("CCCCC", 574, 1, "train"),
    "cones_C_85": ("CCCCC", 85, 1, "train"), "cones_C_785": ("CCCCC", 785, 1, "train"),
    "cones_C_520": ("CCCC", 520, 1, "train"),
}

# the demonstrator chosen by measurement (docs/domains/metadrive.md): IDM around the accident scenes, our route
# lane keeping on the roundabouts (the stock PPO expert leaves the road there from spawn lane 2), else the expert
def chosen(blocks, acc):
    return "idm" if acc else "route" if blocks == "OOOOO" else "expert"


# ------------------------------------------------------------------------------------------ without the suite
def test_catalogue_matches_reference_table():
    tasks = select_tasks("metadrive/*")
    assert sorted(t.short_name for t in tasks) == sorted(REFERENCE)
    for t in tasks:
        blocks, seed, acc, split = REFERENCE[t.short_name]
        p = t.params
        assert (p["blocks"], p["accident_prob"], t.split) == (blocks, acc, split), t.name
        assert p["map_seed"] == (0 if seed is None else seed), t.name
        assert t.group == "def_default" == t.reference["group"] and t.split == t.reference["split"]
        assert t.reward_scale == t.reference["reward_scale"] == 1 and t.episode_sparsity == 2
        assert t.obs_dim == 275 and t.action_dim == 2 and t.episode_length == 1000
        assert p["lane_num"] == 3 and p["traffic_density"] == 0 and p["lidar"]["num_lasers"] == 240
        assert p["demonstrator"] == chosen(blocks, acc)  # measured: see docs/domains/metadrive.md
        assert p["demonstrator_why"] == mdd.DEMONSTRATOR_WHY[p["demonstrator"]]
        assert t.runnable and t.extra == "metadrive"
    assert len([t for t in tasks if t.split == "test"]) == 4
    assert get_task("cones_C_520").params["blocks"] == "CCCC"  # the authors' quirk, kept
    assert get_task("def_T_98").reference["expert_score"] == pytest.approx(480.0611794558633)


def test_measured_scores_are_shipped_for_every_task():
    scores = mdd.measured_scores()
    for t in select_tasks("metadrive/*"):
        s = scores[t.name]
        assert s["demonstrator"] == t.params["demonstrator"], t.name
        assert t.random_score == s["random_score"] and t.demonstrator_score == s["demonstrator_score"]
        assert t.demonstrator_score > t.random_score + 100, t.name
        if t.split == "train":  # the acceptance bar, on every training map (roundabouts included)
            assert s["demonstrator_arrive_rate"] >= 0.9, t.name


def test_import_is_cheap_and_suite_free():
    assert_import_is_cheap(["metadrive/def_S"], ["metadrive", "panda3d", "pygame"])


def test_missing_suite_names_the_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "metadrive", None)
    monkeypatch.setitem(sys.modules, "metadrive.engine.base_engine", None)
    with pytest.raises(MissingExtraError, match=r"flowdpt\[metadrive\].*metadrive-simulator==0.4.3"):
        get_task("metadrive/def_S").make_env(0)


# ------------------------------------------------------------------------------------------ with the suite
@pytest.fixture(scope="module")
def md():
    return pytest.importorskip("metadrive")


@pytest.fixture
def env_of():
    """``env_of(task_name)`` makes the task's env; every one is closed afterwards (one engine per process)."""
    made = []

    def make(name):
        env = get_task(name).make_env(0)
        made.append(env)
        return env
    yield make
    for e in made:
        e.close()


def test_offline_env_full_episode_and_obs_correction(md, no_network, env_of):
    env = env_of("metadrive/def_S")
    obs, info = env.reset(seed=0)
    assert obs.shape == (275,) and obs.dtype == np.float32 and env.observation_space.contains(obs)
    assert env.action_space.shape == (2,) and np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    raw = env.unwrapped.md.observations["default_agent"].observe(env.unwrapped.agent)
    for i in range(275):  # the authors' correction, and nothing else
        want = 1.0 - raw[i] if i in (10, 15) else raw[i]
        assert obs[i] == pytest.approx(want, abs=1e-6), i
    demo = get_task("metadrive/def_S").make_demonstrator(env)
    (ep,) = policy_episodes(env, demo, 1, seed=0)  # a whole episode, offline, to its end
    assert ep.info["arrive_dest"] and ep.info["success"] and ep.steps < 1000
    assert ep.ret > 300


def test_map_is_fixed_per_task_across_resets_and_processes(md, env_of):
    env = env_of("metadrive/cones_C_859")
    sigs, lanes = [], set()
    for seed in range(4):
        env.reset(seed=seed)
        sigs.append(json.dumps(mdd.map_signature(env.unwrapped), default=float))
        lanes.add(env.unwrapped.spawn_lane)
    assert all(s == sigs[0] for s in sigs)
    sig = json.loads(sigs[0])
    assert sig["blocks"] == ["FirstPGBlock"] + ["Curve"] * 5 and len(sig["objects"]) > 5  # the accident scenes
    assert len(lanes) > 1  # the spawn lane stays random, as in the paper
    env.close()
    code = ("import json; from flowdpt.tasks import get_task; from flowdpt.tasks.domains import metadrive as m; "
            "e = get_task('metadrive/cones_C_859').make_env(7); e.reset(seed=123); "
            "print(json.dumps(m.map_signature(e), default=float)); e.close()")
    out = subprocess.run([sys.executable, "-W", "ignore", "-c", code], check=True, timeout=120, capture_output=True,
                         text=True).stdout.strip().splitlines()[-1]
    assert out == sigs[0]
    other = env_of("metadrive/cones_C_69")  # another seed, another map
    other.reset(seed=0)
    assert json.dumps(mdd.map_signature(other.unwrapped), default=float) != sigs[0]


@pytest.mark.parametrize("kind", ["expert", "idm", "route"])
def test_demonstrator_answers_while_our_action_drives(md, env_of, kind):
    task = get_task("metadrive/def_C_69")
    env = env_of(task.name)
    demo = mdd.make_demonstrator(env.unwrapped, kind)
    obs, _ = env.reset(seed=0)
    demo.reset()
    wanted = []
    for _ in range(60):  # full brake, straight: the car must stay put whatever the demonstrator says
        a = demo(obs)
        assert a.shape == (2,) and a.dtype == np.float32 and np.all(np.abs(a) <= 1)
        wanted.append(a)
        obs, r, term, trunc, info = env.step(np.array([0.0, -1.0], np.float32))
        assert not term and not trunc
    assert env.unwrapped.agent.speed_km_h < 1.0
    assert np.mean([w[1] for w in wanted]) > 0.3  # the demonstrator wanted to drive off
    np.testing.assert_allclose(info["action"], [0.0, -1.0])
    for _ in range(60):  # and full throttle: it moves
        env.step(np.array([0.0, 1.0], np.float32))
    assert env.unwrapped.agent.speed_km_h > 20


def test_route_demonstrator_arrives_from_the_outer_lane_of_a_roundabout(md, no_network, env_of):
    task = get_task("metadrive/def_O_291")
    env = env_of(task.name)
    seed = next(s for s in range(50) if env.reset(seed=s)[1]["spawn_lane"] == 2)  # where the PPO expert fails
    demo = task.make_demonstrator(env)
    assert isinstance(demo, mdd.RouteDemonstrator)
    (ep,) = policy_episodes(env, demo, 1, seed=seed)
    assert env.unwrapped.spawn_lane == 2 and ep.info["arrive_dest"] and ep.steps < 1000, ep.info
    assert ep.ret > 650  # the authors' expert: 732


def test_one_engine_per_process(md, env_of):
    env_of("metadrive/def_S").reset(seed=0)
    with pytest.raises(FlowDPTError, match="one environment per process"):
        get_task("metadrive/def_C_69").make_env(0)


def test_asset_download_raises_instead(md):
    get_task("metadrive/def_S")  # the patch is installed by the env factory
    mdd._import_metadrive()
    import metadrive.engine.base_engine as be
    with pytest.raises(FlowDPTError, match="never downloads"):
        be.pull_asset(update=False)


def test_collect_one_task(md, no_network, tmp_path):
    from flowdpt.collection.collect import CollectConfig, collect, task_dir
    from flowdpt.data.format import history_files, metadata_path, read_history
    task = get_task("metadrive/cones_S")
    (row,) = collect(task.name, tmp_path, CollectConfig(episodes=2, score_episodes=1, workers=1), progress=False)
    h = read_history(history_files(task_dir(tmp_path, task))[0])
    assert h["observation"].shape == (row["transitions"], 275) and h["demonstrator_action"].shape[1] == 2
    assert np.all(np.abs(h["demonstrator_action"]) <= 1)
    meta = json.loads(metadata_path(task_dir(tmp_path, task)).read_text())
    assert meta["demonstrator_success"] == 1.0 and meta["demonstrator_score"] > meta["random_score"] + 100
