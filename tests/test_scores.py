"""Normalisation, IQM and the stratified-bootstrap CI used by `flowdpt eval` / `flowdpt demo`.

The IQM follows the standard definition (Agarwal et al. 2021, "Deep RL at the edge of the statistical
precipice"): the 25 %-trimmed mean of all run x task scores, i.e. scipy.stats.trim_mean(x, 0.25) on the
flattened array; the tests compare against scipy rather than against any RL-specific package.
"""
import json
import math

import numpy as np
import pytest
from scipy import stats

from flowdpt.errors import FlowDPTError
from flowdpt.evaluation import (Aggregate, IQMResult, ScoreError, aggregate, group_records, iqm, iqm_ci,
                                iqm_episode_range, normalize)
from flowdpt.evaluation import scores as scores_mod


# ------------------------------------------------------------------------------------------------ normalize

def test_normalize_scalar_and_array():
    assert normalize(5.0, 0.0, 10.0) == 0.5
    assert isinstance(normalize(5, 0, 10), float)
    assert normalize(-2.0, -2.0, 3.0) == 0.0
    assert normalize(3.0, -2.0, 3.0) == 1.0
    out = normalize(np.array([0.0, 10.0, 20.0]), 0.0, 10.0)
    np.testing.assert_allclose(out, [0.0, 1.0, 2.0])
    # anchors broadcast per task column; a demonstrator below random (cost-like returns) still maps to 1
    m = normalize(np.array([[1.0, -5.0]]), np.array([0.0, -10.0]), np.array([2.0, -20.0]))
    np.testing.assert_allclose(m, [[0.5, -0.5]])
    assert math.isnan(normalize(float("nan"), 0.0, 1.0))         # a missing episode stays missing


@pytest.mark.parametrize("random_score, demo_score, words", [
    (1.0, 1.0, ["demonstrator_score", "random_score", "equals"]),
    (None, 1.0, ["random_score", "None"]),
    (0.0, None, ["demonstrator_score", "None"]),
    (float("nan"), 1.0, ["random_score", "not finite"]),
    (0.0, float("nan"), ["demonstrator_score", "not finite"]),
    (0.0, float("inf"), ["demonstrator_score", "not finite"]),
    ("abc", 1.0, ["random_score", "not a number"]),
])
def test_normalize_bad_anchors(random_score, demo_score, words):
    with pytest.raises(ValueError) as info:
        normalize(1.0, random_score, demo_score)
    assert isinstance(info.value, FlowDPTError)                  # the CLI prints it as one clean line
    for w in words:
        assert w in str(info.value)


def test_normalize_equal_anchors_names_both_values():
    with pytest.raises(ScoreError, match=r"demonstrator_score \(3\.5\) equals random_score \(3\.5\)"):
        normalize([1.0, 2.0], 3.5, 3.5)
    with pytest.raises(ScoreError, match="equals"):                 # one bad task among several
        normalize([1.0, 2.0], np.array([0.0, 1.0]), np.array([1.0, 1.0]))


# ------------------------------------------------------------------------------------------------------ iqm

def test_iqm_known_values():
    assert iqm(np.arange(1, 9)) == 4.5                           # mean of 3, 4, 5, 6
    assert iqm([7.0]) == 7.0
    assert iqm(np.arange(1, 5)) == 2.5                           # 2 and 3
    assert iqm([1, 2, 3, 4, 1000]) == pytest.approx(3.0)         # cut int(1.25) = 1 each end: the outlier goes


@pytest.mark.parametrize("shape", [(8,), (10, 50), (3, 7), (4, 4, 3), (13,)])
def test_iqm_matches_scipy_trim_mean(shape):
    x = np.random.default_rng(sum(shape)).standard_cauchy(shape)
    assert iqm(x) == pytest.approx(stats.trim_mean(x.ravel(), 0.25), rel=1e-12, abs=1e-12)


def test_iqm_ignores_nan_and_rejects_empty():
    assert iqm([1, 2, np.nan, 3, 4, 5, 6, 7, 8, np.nan]) == 4.5
    with pytest.raises(ScoreError, match="empty"):
        iqm([])
    with pytest.raises(ScoreError, match="empty"):
        iqm([np.nan, np.nan])


# --------------------------------------------------------------------------------------------------- iqm_ci

def _scores(runs=10, tasks=50, seed=1):
    return np.random.default_rng(seed).normal(0.7, 0.25, size=(runs, tasks))


def test_iqm_ci_point_is_iqm_and_inside_ci():
    s = _scores()
    r = iqm_ci(s)
    assert isinstance(r, IQMResult)
    assert r.iqm == iqm(s)
    assert r.low < r.iqm < r.high
    assert (r.n_runs, r.n_tasks) == (10, 50)
    assert r.high - r.low < 0.1                                 # 500 scores of sd 0.25: a narrow interval


def test_iqm_ci_reproducible_bit_for_bit():
    s = _scores()
    a, b = iqm_ci(s, seed=123), iqm_ci(s.copy(), seed=123)
    assert (a.low, a.high) == (b.low, b.high)                     # exact, not approx
    c = iqm_ci(s, seed=124)
    assert (c.low, c.high) != (a.low, a.high)
    assert c.iqm == a.iqm                                       # the point estimate has no randomness


def test_iqm_ci_does_not_depend_on_block_size(monkeypatch):
    """Replicates are drawn in memory-bounded blocks; the block size must not change a single bit."""
    s = _scores(6, 9)
    whole = iqm_ci(s, n_boot=500, seed=5)
    monkeypatch.setattr(scores_mod, "_MAX_BLOCK_ENTRIES", 54 * 7)   # 7 replicates per block, ragged last block
    blocked = iqm_ci(s, n_boot=500, seed=5)
    assert (blocked.low, blocked.high) == (whole.low, whole.high)


def test_iqm_ci_is_stratified():
    """Tasks live in disjoint value ranges; every replicate must keep each task's run count in its own range.

    Task j's runs are in [10 j, 10 j + 1].  With 3 runs on each of 4 tasks (12 entries) the IQM cuts 3 entries
    from each end, so it averages the 6 middle entries.  If runs stayed in their tasks, the resampled multiset
    always holds exactly 3 entries from each range, so the middle 6 are the 3 of task 1 and 3 of task 2 and the
    IQM lies in [15, 16].  A non-stratified bootstrap (runs pooled across tasks) would often put 4+ entries in
    one range and push some replicates far outside that interval; the CI stays inside it.
    """
    rng = np.random.default_rng(0)
    s = np.stack([10.0 * j + rng.random(3) for j in range(4)], axis=1)   # (3 runs, 4 tasks)
    r = iqm_ci(s, n_boot=5000, ci=0.999, seed=0)
    assert 15.0 <= r.low <= r.iqm <= r.high <= 16.0

    # Also the replicates themselves: rebuild the exact resampled entries the implementation draws.
    values, off, cnt, _, _ = scores_mod._stratified_entries(s)
    u = np.random.default_rng(0).random((2000, values.size))
    idx = off + np.minimum((u * cnt).astype(np.int64), cnt - 1)
    task_of_entry = np.repeat(np.arange(4), 3)
    assert np.all(idx // 3 == task_of_entry)                      # every draw stays in the entry's own task
    assert np.all(np.floor(values[idx] / 10) == task_of_entry)


def test_iqm_ci_agrees_with_scipy_multisample_bootstrap():
    """scipy.stats.bootstrap resamples several samples independently; with one sample per task that is the
    same stratified bootstrap (it only needs >= 2 runs per task).  Different random streams, so the
    endpoints agree only up to Monte-Carlo error."""
    s = np.random.default_rng(7).normal(0.5, 0.3, size=(6, 8))

    def stat(*samples, axis=-1):
        return stats.trim_mean(np.concatenate(samples, axis=axis), 0.25, axis=axis)

    ref = stats.bootstrap(tuple(s.T), stat, method="percentile", n_resamples=20000, rng=3, vectorized=True)
    ours = iqm_ci(s, n_boot=20000, seed=3)
    width = ours.high - ours.low
    assert ours.low == pytest.approx(ref.confidence_interval.low, abs=0.05 * width)
    assert ours.high == pytest.approx(ref.confidence_interval.high, abs=0.05 * width)


def test_iqm_ci_nan_dropped_within_task():
    s = _scores(5, 4)
    with_nan = np.vstack([s, np.full((2, 4), np.nan)])           # two extra runs that never happened
    with_nan[0, 3] = np.nan                                      # and one missing run on task 3
    ref = s.copy()
    ref[0, 3] = np.nan
    a = iqm_ci(with_nan, n_boot=300, seed=2)
    assert a.iqm == iqm(ref)
    assert (a.n_runs, a.n_tasks) == (5, 4)
    # a task with no score at all is absent, not zero
    s2 = np.hstack([s, np.full((5, 1), np.nan)])
    assert iqm_ci(s2, n_boot=50).n_tasks == 4
    assert iqm_ci(s2, n_boot=300, seed=2).to_dict() == iqm_ci(s, n_boot=300, seed=2).to_dict()


def test_iqm_ci_single_run_has_zero_width():
    s = np.array([[0.1, 0.5, 0.9, 1.2]])
    r = iqm_ci(s, n_boot=100)
    assert r.low == r.iqm == r.high == iqm(s)
    assert (r.n_runs, r.n_tasks) == (1, 4)


def test_iqm_ci_higher_confidence_is_wider():
    s = _scores(8, 10)
    r90, r99 = iqm_ci(s, ci=0.90), iqm_ci(s, ci=0.99)
    assert r99.low <= r90.low and r90.high <= r99.high


@pytest.mark.parametrize("bad, kwargs, match", [
    (np.ones(5), {}, "2-D"),
    (np.full((2, 2), np.nan), {}, "every entry is NaN"),
    (np.array([[1.0, np.inf]]), {}, "inf"),
    (np.ones((2, 2)), {"n_boot": 0}, "n_boot"),
    (np.ones((2, 2)), {"n_boot": 2.5}, "n_boot"),
    (np.ones((2, 2)), {"ci": 1.0}, "ci"),
    (np.ones((2, 2)), {"ci": 95}, "ci"),
])
def test_iqm_ci_errors(bad, kwargs, match):
    with pytest.raises(ScoreError, match=match):
        iqm_ci(bad, **kwargs)


def test_iqm_ci_large_is_vectorised():
    """n_boot 2000 on 10 x 50 runs in tens of milliseconds; no timing assert (shared CI machines), but a
    Python loop over replicates would make this test noticeably slow."""
    r = iqm_ci(_scores(10, 50), n_boot=2000)
    assert r.low < r.high


def test_iqm_result_dict_round_trip():
    r = iqm_ci(_scores(3, 4), n_boot=100)
    d = r.to_dict()
    json.dumps(d, allow_nan=False)
    assert all(type(v) in (float, int) for v in d.values())
    assert IQMResult.from_dict(d) == r


# ------------------------------------------------------------------------------------------------ records

def _records(tasks=4, seeds=3, episodes=10, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for t in range(tasks):
        for s in range(seeds):
            for e in range(1, episodes + 1):
                raw = 10.0 * (e / episodes) + rng.normal(0, 0.5)
                out.append({"task": f"task{t}", "seed": s, "episode": e, "raw": raw,
                            "normalized": normalize(raw, 0.0, 10.0), "split": "test" if t % 2 else "train",
                            "family": "point_goal" if t < 2 else "lqr"})
    return out


def test_aggregate_curve_equals_iqm_ci_of_the_matrix():
    recs = _records()
    agg = aggregate(recs, n_boot=500, seed=4)
    assert isinstance(agg, Aggregate)
    assert sorted(agg.curve) == list(range(1, 11))
    e = 7
    m = np.array([[r["normalized"] for r in recs if r["episode"] == e and r["seed"] == s] for s in range(3)])
    # records are task-major, so row s lists task0..task3 in order
    assert agg.curve[e] == iqm_ci(m, n_boot=500, seed=4)
    assert agg.curve[e].n_runs == 3 and agg.curve[e].n_tasks == 4
    assert agg.curve[10].iqm > agg.curve[1].iqm


def test_aggregate_per_task_means_and_meta():
    recs = _records()
    agg = aggregate(recs, n_boot=50)
    s = agg.per_task["task1"]
    mine = [r["normalized"] for r in recs if r["task"] == "task1"]
    assert s.mean == pytest.approx(np.mean(mine))
    assert (s.family, s.split, s.n_runs) == ("point_goal", "test", 3)
    ep3 = [r["normalized"] for r in recs if r["task"] == "task1" and r["episode"] == 3]
    assert s.curve[3] == pytest.approx(np.mean(ep3))
    raw = aggregate(recs, key="raw", n_boot=50).per_task["task1"]
    assert raw.mean == pytest.approx(np.mean([r["raw"] for r in recs if r["task"] == "task1"]))


def test_aggregate_to_dict_is_strict_json():
    recs = _records(tasks=2, seeds=2, episodes=3)
    recs[0] = {**recs[0], "normalized": None}                   # a missing score
    for r in recs:
        r["seed"] = np.int64(r["seed"])                         # numpy scalars from a vectorised env
        r["episode"] = np.int64(r["episode"])
    d = aggregate(recs, n_boot=50).to_dict()
    text = json.dumps(d, allow_nan=False)
    back = json.loads(text)
    assert back["key"] == "normalized" and back["x"] == "episode"
    assert [row["episode"] for row in back["curve"]] == [1, 2, 3]
    assert back["bootstrap"]["seed"] == 0 and back["bootstrap"]["n_boot"] == 50
    assert set(back["per_task"]) == {"task0", "task1"}
    assert back["per_task"]["task0"]["curve"][0]["episode"] == 1
    # the curve rows convert back into the plot functions' input
    curve = {row["episode"]: IQMResult.from_dict(row) for row in back["curve"]}
    assert curve[2] == aggregate(recs, n_boot=50).curve[2]


def test_aggregate_offline_x_field():
    recs = [{"task": f"t{t}", "seed": s, "prompt_size": p, "normalized": p / 1000 + 0.01 * s}
            for t in range(3) for s in range(2) for p in (64, 256, 1024)]
    agg = aggregate(recs, x="prompt_size", n_boot=50)
    assert list(agg.curve) == [64, 256, 1024]
    assert agg.to_dict()["curve"][0]["prompt_size"] == 64
    assert agg.per_task["t0"].family is None


def test_aggregate_errors():
    recs = _records(tasks=2, seeds=1, episodes=2)
    with pytest.raises(ScoreError, match="no records"):
        aggregate([])
    with pytest.raises(ScoreError, match="record 1 repeats task='task0'"):
        aggregate([recs[0], dict(recs[0])])
    with pytest.raises(ScoreError, match=r"record 0 has no 'seed' field"):
        aggregate([{k: v for k, v in recs[0].items() if k != "seed"}])
    with pytest.raises(ScoreError, match="not a number"):
        aggregate([{**recs[0], "normalized": "high"}])
    with pytest.raises(ScoreError, match="infinite"):
        aggregate([{**recs[0], "normalized": float("inf")}])
    with pytest.raises(ScoreError, match="family='lqr' here but 'point_goal'"):
        aggregate([recs[0], {**recs[1], "family": "lqr"}])


def test_iqm_episode_range_averages_runs_first():
    recs = _records(tasks=4, seeds=3, episodes=10)
    r = iqm_episode_range(recs, 8, 10, n_boot=400, seed=1)
    means = np.array([[np.mean([x["normalized"] for x in recs
                                if x["task"] == f"task{t}" and x["seed"] == s and 8 <= x["episode"] <= 10])
                       for t in range(4)] for s in range(3)])
    assert r == iqm_ci(means, n_boot=400, seed=1)
    assert (r.n_runs, r.n_tasks) == (3, 4)                       # runs x tasks, not runs x tasks x episodes
    assert r.iqm > iqm_episode_range(recs, 1, 1, n_boot=10).iqm


def test_iqm_episode_range_errors():
    recs = _records(tasks=2, seeds=2, episodes=10)
    with pytest.raises(ScoreError, match="empty"):
        iqm_episode_range(recs, 5, 4)
    with pytest.raises(ScoreError, match="no records with episode in 11..12"):
        iqm_episode_range(recs, 11, 12)
    partial = [r for r in recs if not (r["task"] == "task1" and r["seed"] == 0 and r["episode"] == 9)]
    with pytest.raises(ScoreError, match=r"task 'task1' seed=0 has 2 of the 3 episodes"):
        iqm_episode_range(partial, 8, 10)


def test_group_records():
    recs = _records()
    by_family = group_records(recs, "family")
    assert set(by_family) == {"point_goal", "lqr"}
    assert sum(map(len, by_family.values())) == len(recs)
    held_out = aggregate(group_records(recs, "split")["test"], n_boot=50)
    assert set(held_out.per_task) == {"task1", "task3"}
    with pytest.raises(ScoreError, match="no 'domain' field"):
        group_records(recs, "domain")


def test_beats_needs_a_mean_gain_that_is_not_one_tasks_noise():
    from flowdpt.evaluation.scores import beats
    base = {"a": 0.5, "b": 0.5, "c": 0.5, "d": 0.5}
    assert beats({"a": 0.6, "b": 0.62, "c": 0.58, "d": 0.61}, base)      # every task up: paired t far above 2
    assert beats({"a": 1.4, "b": 0.5, "c": 0.51, "d": 0.5}, base)        # one task up, none down: dominance
    assert not beats({"a": 1.4, "b": 0.4, "c": 0.5, "d": 0.5}, base)     # one up, one down 0.1: noise
    assert not beats({"a": 0.51, "b": 0.51, "c": 0.51, "d": 0.51}, base)  # within the tie
    assert not beats(base, base)
    with pytest.raises(ValueError, match=r"same tasks.*\['e'\]"):
        beats({**base, "e": 1.0}, base)
