"""The multimodal ``detour`` family: shapes, determinism, both modes, the demonstrator solves it, the mean fails."""
import math

import numpy as np

from flowdpt.tasks.detour import segment_hits_disk
from flowdpt.tasks import get_task, policy_episodes, select_tasks
from flowdpt.tasks import detour

HELD_OUT = "detour/angle-050.6"


def _env_demo(name=HELD_OUT, seed=0):
    task = get_task(name)
    env = task.make_env(seed)
    return task, env, task.make_demonstrator(env)


def test_catalogue_split_and_shapes():
    tasks = select_tasks("detour/*")
    train = [t for t in tasks if t.split == "train"]
    test = [t for t in tasks if t.split == "test"]
    assert (len(train), len(test)) == (detour.N_TRAIN, detour.N_TEST)
    assert {t.group for t in tasks} == {"detour"} and all((t.obs_dim, t.action_dim) == (2, 2) for t in tasks)
    train_angles = {t.params["angle_deg"] for t in train}
    step = 360.0 / detour.N_TRAIN
    for t in test:  # held out: half-way between two training directions, never one of them
        a = t.params["angle_deg"]
        assert a not in train_angles and min(abs((a - b + 180) % 360 - 180) for b in train_angles) == step / 2
    task, env, _ = _env_demo()
    obs, _ = env.reset(seed=3)
    assert obs.shape == (2,) and obs.dtype == np.float32 and np.allclose(obs, detour.START)
    obs, r, term, trunc, info = env.step(np.zeros(2, np.float32))
    assert obs.shape == (2,) and isinstance(r, float) and not term and not trunc and not info["crashed"]


def test_episodes_are_deterministic_in_the_seed():
    runs = []
    for _ in range(2):
        task, env, demo = _env_demo()
        runs.append([(e.ret, e.steps) for e in policy_episodes(env, demo, 6, seed=11)])
    assert runs[0] == runs[1]


def test_demonstrator_takes_both_sides_at_the_start():
    """The decision state is the start: over reset seeds the first action goes left and right, each about half
    the time, and the two actions are mirror images about the direction to the obstacle."""
    task, env, demo = _env_demo()
    u = np.array([math.cos(math.radians(task.params["angle_deg"])), math.sin(math.radians(task.params["angle_deg"]))])
    n = np.array([-u[1], u[0]])
    firsts = []
    for seed in range(60):
        obs, _ = env.reset(seed=seed)
        demo.reset()
        firsts.append(np.asarray(demo(obs), np.float64))
    lateral = np.array([a @ n for a in firsts])
    left, right = (lateral > 0).sum(), (lateral < 0).sum()
    assert left + right == 60 and 15 <= left <= 45, (left, right)
    a_l, a_r = firsts[int(np.argmax(lateral))], firsts[int(np.argmin(lateral))]
    assert np.allclose(a_l @ u, a_r @ u, atol=1e-6) and np.allclose(a_l @ n, -(a_r @ n), atol=1e-6)
    assert np.degrees(np.arccos(np.clip(a_l @ a_r, -1, 1))) > 90  # far apart: two modes, not one blurred one


def test_demonstrator_solves_every_task_on_either_side():
    for task in select_tasks("detour/*"):
        env = task.make_env(0)
        demo = task.make_demonstrator(env)
        eps = policy_episodes(env, demo, 8, seed=0)
        assert not any(e.info["crashed"] for e in eps), task.name
        assert all(e.info["distance"] < 1e-6 for e in eps), task.name  # on the goal at the end
        rets = [e.ret for e in eps]
        assert max(rets) - min(rets) < 1e-6, (task.name, rets)  # both detours equally good


def test_the_mean_of_the_two_modes_hits_the_obstacle():
    """What a unimodal head averaging the modes does at the decision state: it walks into the obstacle."""
    for task in select_tasks("detour/*"):
        env = task.make_env(0)
        demo = task.make_demonstrator(env)
        obs, _ = env.reset(seed=0)
        mean = (demo.action(obs, +1) + demo.action(obs, -1)) / 2
        obs, r, term, _, info = env.step(mean)
        assert term and info["crashed"] and r == 0.0, task.name
        # ... while either mode clears it, with room to spare: a 10-degree error towards the obstacle still does
        for side in (+1, -1):
            a = demo.action(np.asarray(detour.START), side).astype(np.float64)
            c, s = math.cos(math.radians(10) * side), math.sin(math.radians(10) * side)
            worse = np.array([c * a[0] + s * a[1], -s * a[0] + c * a[1]])  # rotated towards the axis
            p = np.asarray(detour.START)
            assert not segment_hits_disk(p, p + detour.STEP_SIZE * worse, env.unwrapped.obstacle,
                                         detour.OBSTACLE_RADIUS), (task.name, side)


def test_state_off_the_axis_fixes_the_side():
    """Once a step has been taken to one side, the demonstrator's action no longer depends on its coin."""
    task, env, demo = _env_demo()
    obs, _ = env.reset(seed=0)
    demo.reset()
    obs, *_ = env.step(demo.action(obs, -1))
    acts = set()
    for seed in range(20):
        env.reset(seed=seed)
        demo.reset()
        acts.add(tuple(np.round(demo(obs), 6)))
    assert len(acts) == 1


def test_random_actions_score_far_below_the_demonstrator():
    task, env, demo = _env_demo()
    d = np.mean([e.ret for e in policy_episodes(env, demo, 4, seed=0)])
    rng = np.random.default_rng(0)
    r = np.mean([e.ret for e in policy_episodes(env, lambda o: rng.uniform(-1, 1, 2), 30, seed=0)])
    assert d > 10 and r < 1.0, (d, r)
