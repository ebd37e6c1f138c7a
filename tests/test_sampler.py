"""The DPT sampler on data written by hand, where every row says which (task, file, step) it is.

Observations of the hand-written dataset encode (task id, file id, step) (see conftest.encode), actions and
rewards encode the step too, so each sampled row can be traced back to the stored transition it came from.
"""
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from flowdpt.data import DPTBatchSampler, DPTDataset, collate_groups, iterate_batches
from flowdpt.data.catalog import index_file
from flowdpt.data.format import read_history
from flowdpt.errors import DatasetError

from conftest import HAND_CONTEXT_LEN, decode

L = HAND_CONTEXT_LEN


def task_stats(ht):
    x = ht.all_obs()
    return x.mean(0), x.std(0, ddof=1)


def pooled_stats(hts):
    x = np.concatenate([h.all_obs() for h in hts])
    return x.mean(0), x.std(0, ddof=1)


def unnorm(x, mean, std):
    return np.asarray(x, np.float64) * (std + 1e-6) + mean


@pytest.fixture(scope="module")
def ds_all(handmade):
    return DPTDataset(handmade.root, context_len=L, split=None, samples_per_epoch=600, seed=7, preload=True)


def trace(handmade, item, mean, std):
    """Check one item against the stored data; return (file id, query step, sorted window steps)."""
    ht = handmade.tasks[item["task"]]
    scale = {"Hopper-v4": 0.1, "handmade/task-c": 2.5}.get(item["task"], 1.0)
    assert item["context_observations"].shape == (L, ht.obs_dim)
    assert item["context_actions"].shape == (L, ht.act_dim)
    assert item["context_rewards"].shape == (L,)
    assert item["query_observation"].shape == (ht.obs_dim,) and item["target_action"].shape == (ht.act_dim,)
    # the query: the unique stored row whose observation equals the un-normalised query observation
    raw_q = unnorm(item["query_observation"], mean, std)
    dists = []
    for fid, f in enumerate(ht.files):
        d = np.abs(f["observation"].astype(np.float64) - raw_q).max(1)
        dists += [(float(v), fid, int(j)) for j, v in enumerate(d)]
    dists.sort()
    assert dists[0][0] < 0.05 and dists[1][0] > 0.5, f"query matches no unique stored row: {dists[:2]}"
    _, fid, qg = dists[0]
    f = ht.files[fid]
    np.testing.assert_array_equal(item["target_action"], f["demonstrator_action"][qg])
    # every context row: same task, same file, distinct transitions, never the query
    raw_c = unnorm(item["context_observations"], mean, std)
    tids, fids, gs = decode(raw_c)
    assert set(tids.tolist()) == {ht.tid}, f"context rows from other tasks: {set(tids.tolist())}"
    assert set(fids.tolist()) == {fid}, f"context crosses files: {set(fids.tolist())} vs query file {fid}"
    assert len(set(gs.tolist())) == L, "context rows repeat a transition"
    assert qg not in set(gs.tolist()), "the query transition is in its own context"
    np.testing.assert_allclose(raw_c, f["observation"][gs], atol=0.02)
    # (obs, action, reward) permuted jointly: each row's action and reward belong to that row's transition
    np.testing.assert_array_equal(item["context_actions"], f["action"][gs])
    np.testing.assert_allclose(item["context_rewards"], f["reward"][gs] * scale, rtol=1e-6)
    return fid, qg, np.sort(np.append(gs, qg))


def check_window(steps, ep_starts, ep_stops):
    """The window (sorted steps, query last) is: the rest of a start episode, then whole later episodes, then a
    prefix of the query's episode; earlier episodes only as a top-up once every later episode is used.
    Returns the gaps (in episodes) between consecutive episodes of the window."""
    ep = np.searchsorted(ep_starts, steps, side="right") - 1
    touched = np.unique(ep)
    q_ep = ep[-1]
    assert q_ep == touched.max(), "the query is not the chronologically last transition of its window"
    mid = []
    for e in touched:
        s = steps[ep == e]
        assert np.array_equal(s, np.arange(s[0], s[-1] + 1)), f"episode {e} is not taken as one contiguous run"
        starts_at_0, ends_at_end = s[0] == ep_starts[e], s[-1] == ep_stops[e] - 1
        if not starts_at_0:
            mid.append(e)
            assert ends_at_end or e == q_ep, "the start episode is not taken to its end"
        elif e != q_ep:
            assert ends_at_end, f"episode {e} inside the window is not whole"
    assert len(mid) <= 1, f"more than one episode entered mid-way: {mid}"
    if mid:
        earlier = touched[touched < mid[0]]
        if len(earlier):
            assert set(range(mid[0] + 1, len(ep_starts))) <= set(touched.tolist()), \
                "an earlier episode was used while later ones were left"
            return np.array([], int)
    return np.diff(touched)


def test_items_trace_back_to_stored_transitions(handmade, ds_all):
    stats = {n: task_stats(h) for n, h in handmade.tasks.items()}
    idx = {n: [index_file(f["path"], use_cache=False)[0] for f in h.files] for n, h in handmade.tasks.items()}
    seen, files_seen, gaps = {}, {}, []
    for i in range(len(ds_all)):
        it = ds_all[i]
        name = it["task"]
        fid, qg, steps = trace(handmade, it, *stats[name])
        seen[name] = seen.get(name, 0) + 1
        files_seen.setdefault(name, set()).add(fid)
        fi = idx[name][fid]
        if name == "Hopper-v4":  # episode_sparsity 5 (from the authors' table): geometric skipping
            gaps.append(check_window(steps, fi.ep_starts, fi.ep_stops))
        else:  # episode_sparsity 1: the window is contiguous, the query its last step
            np.testing.assert_array_equal(steps, np.arange(qg - L, qg + 1))
            check_window(steps, fi.ep_starts, fi.ep_stops)
    assert set(seen) == set(handmade.tasks), seen
    assert files_seen["Hopper-v4"] == {0, 1}  # both the demonstrator_actions and the expert_action file
    assert files_seen["handmade/task-c"] == {0}, "the 20-step file cannot hold a window and must not be used"
    g = np.concatenate(gaps)
    assert len(g) > 50 and 4.0 < g.mean() < 6.0, f"mean episode skip {g.mean():.2f}, expected ~5"


def test_obs_norm_task_and_group(handmade):
    hm = handmade.tasks
    for mode in ("task", "group"):
        ds = DPTDataset(handmade.root, context_len=L, split=None, obs_norm=mode, samples_per_epoch=80, seed=3)
        for name, ht in hm.items():
            if mode == "task" or name == "Hopper-v4":
                mean, std = task_stats(ht)
            else:  # pooled over the group's *train* tasks (b and c), every row of every file, ddof=1
                mean, std = pooled_stats([hm["handmade/task-b"], hm["handmade/task-c"]])
            np.testing.assert_allclose(ds.norm[name][0], mean, rtol=1e-6, err_msg=f"{mode} {name}")
            np.testing.assert_allclose(ds.norm[name][1], std + 1e-6, rtol=1e-5, err_msg=f"{mode} {name}")
        for i in range(len(ds)):
            it = ds[i]
            name = it["task"]
            if mode == "task" or name == "Hopper-v4":
                mean, std = task_stats(hm[name])
            else:
                mean, std = pooled_stats([hm["handmade/task-b"], hm["handmade/task-c"]])
            trace(handmade, it, mean, std)
    # the two modes differ where a group has several tasks
    a = DPTDataset(handmade.root, context_len=L, split=None, obs_norm="task").norm["handmade/task-d"][0]
    b = DPTDataset(handmade.root, context_len=L, split=None, obs_norm="group").norm["handmade/task-d"][0]
    assert np.abs(a - b).max() > 100


def test_permute_flag(handmade):
    stats = {n: task_stats(h) for n, h in handmade.tasks.items()}
    for permute in (False, True):
        ds = DPTDataset(handmade.root, context_len=L, split=None, permute=permute, samples_per_epoch=60, seed=5)
        ordered = []
        for i in range(len(ds)):
            it = ds[i]
            gs = decode(unnorm(it["context_observations"], *stats[it["task"]]))[2]
            ordered.append(bool(np.all(np.diff(gs) > 0)))
        if permute:
            assert sum(ordered) <= 2, "permute=True should shuffle the context"
        else:
            assert all(ordered), "permute=False should keep the context chronological"


def _same(a, b):
    return a["task"] == b["task"] and all(np.array_equal(a[k], b[k]) for k in a if k not in ("task", "group"))


def test_reproducible_by_seed_epoch_index(handmade, ds_all):
    again = DPTDataset(handmade.root, context_len=L, split=None, samples_per_epoch=600, seed=7, preload=False)
    order = [17, 3, 599, 3, 250]
    for i in order:  # any access order, any instance, lazy or preloaded: the same item
        assert _same(ds_all[i], again[i])
        assert _same(ds_all[i], ds_all[i])
    again.set_epoch(1)
    assert sum(not _same(ds_all[i], again[i]) for i in range(40)) >= 38, "a new epoch should give new items"
    again.set_epoch(0)
    assert all(_same(ds_all[i], again[i]) for i in range(10))
    other = DPTDataset(handmade.root, context_len=L, split=None, samples_per_epoch=600, seed=8)
    assert sum(not _same(ds_all[i], other[i]) for i in range(40)) >= 38


def test_batch_sampler_ranks_are_disjoint_and_cover(handmade):
    ds = DPTDataset(handmade.root, context_len=L, split="train", samples_per_epoch=101, seed=2)
    for drop_last in (False, True):
        per_rank = []
        for rank in (0, 1):
            bs = DPTBatchSampler(ds, 4, rank=rank, world_size=2, drop_last=drop_last)
            bs.set_epoch(3)
            batches = list(bs)
            assert len(batches) == len(bs)
            if drop_last:
                assert all(len(b) == 4 for b in batches)
            per_rank.append([i for b in batches for i in b])
            for b in batches:  # rows sorted by group
                gid = [ds.groups.index(ds.group_of(i)) for i in b]
                assert gid == sorted(gid)
        a, b = set(per_rank[0]), set(per_rank[1])
        assert not a & b, "ranks share slots"
        assert len(a) == len(per_rank[0]) and len(b) == len(per_rank[1]), "a slot repeats within a rank"
        if drop_last:
            assert len(per_rank[0]) == len(per_rank[1]), "ranks must run the same number of batches (DDP)"
        else:
            assert a | b == set(range(len(ds))), "the ranks together do not cover the epoch"
    # the order changes with the epoch
    bs = DPTBatchSampler(ds, 4, rank=0, world_size=2)
    bs.set_epoch(0)
    e0 = list(bs)
    bs.set_epoch(1)
    assert list(bs) != e0


def test_collate_groups_shapes(handmade):
    ds = DPTDataset(handmade.root, context_len=L, split="train", samples_per_epoch=64, seed=11)
    dims = {"hopper_v4": (11, 3), "hand": (4, 2)}
    n_batches = 0
    for groups in iterate_batches(ds, 16, epoch=0):
        n_batches += 1
        assert [g.group for g in groups] == sorted(g.group for g in groups)
        assert sum(len(g) for g in groups) == 16
        for g in groups:
            od, ad = dims[g.group]
            B = len(g)
            assert g.query_observation.shape == (B, od) and g.target_action.shape == (B, ad)
            assert g.context_observations.shape == (B, L, od)
            assert g.context_actions.shape == (B, L, ad)
            assert g.context_rewards.shape == (B, L)
            assert all(t.startswith("handmade/") if g.group == "hand" else t == "Hopper-v4" for t in g.tasks)
            assert g.context_observations.dtype == torch.float32
    assert n_batches == 4
    # values: the stacked rows are the items, in arrival order within a group
    items = [ds[i] for i in range(10)]
    out = {g.group: g for g in collate_groups(items)}
    for grp, g in out.items():
        rows = [it for it in items if it["group"] == grp]
        np.testing.assert_array_equal(g.context_actions.numpy(), np.stack([r["context_actions"] for r in rows]))
        assert g.tasks == [r["task"] for r in rows]


@pytest.mark.parametrize("weights,expected", [
    ("volume", {"Hopper-v4": 2000, "handmade/task-b": 900, "handmade/task-c": 600}),  # usable transitions
    ("task", {"Hopper-v4": 1, "handmade/task-b": 1, "handmade/task-c": 1}),
    ("domain", {"Hopper-v4": 2, "handmade/task-b": 1, "handmade/task-c": 1}),  # mujoco vs handmade
    ({"handmade/task-b": 3, "*": 1}, {"Hopper-v4": 1, "handmade/task-b": 4, "handmade/task-c": 1}),
])
def test_task_weights(handmade, weights, expected):
    n = 20_000
    ds = DPTDataset(handmade.root, context_len=L, split="train", weights=weights, samples_per_epoch=n, seed=0)
    names = [t.name for t in ds.tasks]
    freq = np.bincount(ds.plan, minlength=len(names)) / n
    tot = sum(expected.values())
    for k, name in enumerate(names):
        assert freq[k] == pytest.approx(expected[name] / tot, abs=0.015), (weights, name, freq)
    for i in range(0, 200, 20):  # items follow the plan
        assert ds[i]["task"] == names[ds.plan[i]]


def test_domain_share(handmade):
    n = 20_000
    ds = DPTDataset(handmade.root, context_len=L, split="train", weights="domain", domain_share={"mujoco": 3},
                    samples_per_epoch=n, seed=0)
    freq = dict(zip([t.name for t in ds.tasks], np.bincount(ds.plan, minlength=len(ds.tasks)) / n))
    assert freq["Hopper-v4"] == pytest.approx(0.75, abs=0.015)  # mujoco 3 : handmade 1, split over its 2 tasks
    assert freq["handmade/task-b"] == pytest.approx(0.125, abs=0.015)


@pytest.mark.parametrize("share", [1.0, 0.5])
def test_independent_query(handmade, ds_all, share):
    """The query is a stored transition outside its context with the demonstrator's label at that step; with
    share p, about p of the queries leave the window's end (p = 0 is the default sampler, draw for draw)."""
    ds = DPTDataset(handmade.root, context_len=L, split=None, samples_per_epoch=300, seed=7, preload=True,
                    independent_query=share)
    stats = {n: task_stats(h) for n, h in handmade.tasks.items()}
    away = 0
    for i in range(len(ds)):
        it = ds[i]
        _, qg, steps = trace(handmade, it, *stats[it["task"]])  # target = demonstrator action at the query
        away += qg != steps[steps != qg].max() + 1  # the query is not the step right after its context
    assert away / len(ds) == pytest.approx(share, abs=0.1), away
    same = DPTDataset(handmade.root, context_len=L, split=None, samples_per_epoch=600, seed=7, independent_query=0)
    for i in (0, 17, 599):
        a, b = same[i], ds_all[i]
        assert all(np.array_equal(a[k], b[k]) for k in a if k not in ("task", "group"))


def test_late_windows(handmade, ds_all):
    """late_windows=1: every window starts in the last late_fraction of its history (or at the latest start a
    window allows), so its query, the window's last transition, is there too; 0 is the default sampler."""
    frac = 0.2
    ds = DPTDataset(handmade.root, context_len=L, split=None, samples_per_epoch=200, seed=7, preload=True,
                    late_windows=1.0, late_fraction=frac)
    stats = {n: task_stats(h) for n, h in handmade.tasks.items()}
    rel_late, rel_all = [], []
    for i in range(len(ds)):
        it = ds[i]
        fid, qg, _ = trace(handmade, it, *stats[it["task"]])
        n = len(handmade.tasks[it["task"]].files[fid]["observation"])
        assert qg >= min(n - L - 1, int((1 - frac) * n)), (it["task"], fid, qg, n)
        rel_late.append(qg / n)
        fid, qg, _ = trace(handmade, ds_all[i], *stats[ds_all[i]["task"]])
        rel_all.append(qg / len(handmade.tasks[ds_all[i]["task"]].files[fid]["observation"]))
    assert np.mean(rel_late) > 0.8 > np.mean(rel_all) + 0.1, (np.mean(rel_late), np.mean(rel_all))
    same = DPTDataset(handmade.root, context_len=L, split=None, samples_per_epoch=600, seed=7, late_windows=0)
    for i in (0, 17, 599):
        a, b = same[i], ds_all[i]
        assert all(np.array_equal(a[k], b[k]) for k in a if k not in ("task", "group"))
    with pytest.raises(ValueError, match="late_windows.*1.5"):
        DPTDataset(handmade.root, context_len=L, late_windows=1.5)
    with pytest.raises(ValueError, match="late_fraction.*0"):
        DPTDataset(handmade.root, context_len=L, late_fraction=0)


@pytest.mark.parametrize("queries", [1, 6])
def test_context_query(handmade, ds_all, queries):
    """context_query=1: every query state is one of its context's transitions (the window's end excluded),
    labelled with the demonstrator's action at that step, so the answer is in the context; the window itself
    is the default sampler's. 0 is the default sampler, draw for draw; shares that add up past 1 are errors."""
    ds = DPTDataset(handmade.root, context_len=L, split=None, samples_per_epoch=100, seed=7, preload=True,
                    context_query=1.0, queries=queries)
    stats = {n: task_stats(h) for n, h in handmade.tasks.items()}
    picked = set()
    for i in range(len(ds)):
        it = ds[i]
        ht = handmade.tasks[it["task"]]
        mean, std = stats[it["task"]]
        _, cf, cg = decode(unnorm(it["context_observations"], mean, std))
        qobs, qact = np.atleast_2d(it["query_observation"]), np.atleast_2d(it["target_action"])
        assert len(qobs) == queries
        _, qf, qg = decode(unnorm(qobs, mean, std))
        assert set(qg.tolist()) <= set(cg.tolist()) and set(qf.tolist()) == set(cf.tolist()), (qg, cg)
        for j in range(queries):  # the query row is its context row, its target the demonstrator's action there
            row = int(np.flatnonzero(cg == qg[j])[0])
            np.testing.assert_allclose(qobs[j], it["context_observations"][row], atol=1e-5)
            np.testing.assert_array_equal(qact[j], ht.files[int(qf[j])]["demonstrator_action"][qg[j]])
        picked.add(int(qg[0] - cg.min()))
        rows = lambda x: sorted(map(tuple, x["context_observations"].tolist()))  # noqa: E731
        if queries == 1:
            assert rows(it) == rows(ds_all[i])  # same windows as the default sampler
    assert len(picked) > 20, picked  # spread over the context, not always the same slot
    same = DPTDataset(handmade.root, context_len=L, split=None, samples_per_epoch=600, seed=7, context_query=0)
    for i in (0, 17, 599):
        a, b = same[i], ds_all[i]
        assert all(np.array_equal(a[k], b[k]) for k in a if k not in ("task", "group"))
    with pytest.raises(ValueError, match=r"context_query.*\[0, 0.4\].*0.5"):
        DPTDataset(handmade.root, context_len=L, independent_query=0.6, context_query=0.5)


def test_several_query_states_per_sample(handmade, ds_all):
    """queries=m: m query states, each a stored transition labelled with the demonstrator's action at that step
    and never in the context; the window is the single-query sampler's (its order differs: the shuffle comes
    after the query draws)."""
    m = 6
    ds = DPTDataset(handmade.root, context_len=L, split=None, samples_per_epoch=600, seed=7, preload=True,
                    independent_query=0.5, queries=m)
    one = DPTDataset(handmade.root, context_len=L, split=None, samples_per_epoch=600, seed=7, preload=True,
                     independent_query=0.5)
    stats = {n: task_stats(h) for n, h in handmade.tasks.items()}
    distinct = []
    for i in range(40):
        it = ds[i]
        ht = handmade.tasks[it["task"]]
        assert it["query_observation"].shape == (m, ht.obs_dim) and it["target_action"].shape == (m, ht.act_dim)
        qs = set()
        for j in range(m):
            _, qg, _ = trace(handmade, {**it, "query_observation": it["query_observation"][j],
                                        "target_action": it["target_action"][j]}, *stats[it["task"]])
            qs.add(qg)
        distinct.append(len(qs))
        rows = lambda x: sorted(map(tuple, x["context_observations"].tolist()))  # noqa: E731
        assert rows(it) == rows(one[i])
    assert np.mean(distinct) > 2.5, distinct  # about half the copies leave the window's end, each anew
    with pytest.raises(ValueError, match="queries must be >= 1"):
        DPTDataset(handmade.root, context_len=L, split=None, queries=0)


def test_bad_selection_and_weights(handmade):
    with pytest.raises(DatasetError, match="nope/\\*"):
        DPTDataset(handmade.root, context_len=L, tasks="nope/*")
    with pytest.raises(DatasetError, match=r"task-c.*context_len=700"):
        DPTDataset(handmade.root, context_len=700, tasks="handmade/task-c")
    with pytest.raises(ValueError, match="weights"):
        DPTDataset(handmade.root, context_len=L, weights="bogus")
    with pytest.raises(ValueError, match=r"domain_share.*\['atari'\].*'handmade', 'mujoco'"):
        DPTDataset(handmade.root, context_len=L, weights="domain", domain_share={"atari": 2})
    with pytest.raises(ValueError, match="domain_share needs weights='domain'"):
        DPTDataset(handmade.root, context_len=L, weights="task", domain_share={"mujoco": 2})
    with pytest.raises(ValueError, match="independent_query.*1.5"):
        DPTDataset(handmade.root, context_len=L, independent_query=1.5)
    test_only = DPTDataset(handmade.root, context_len=L, split="test")
    assert [t.name for t in test_only.tasks] == ["handmade/task-d"]


def test_dataloader_workers_lazy_equals_preload(handmade):
    kw = dict(context_len=L, split=None, samples_per_epoch=48, seed=21)
    lazy = DPTDataset(handmade.root, preload=False, **kw)
    pre = DPTDataset(handmade.root, preload=True, **kw)
    assert all(r.arrays is None for rs in lazy.readers for r in rs), "preload=False should read from HDF5"
    assert all(r.arrays is not None for rs in pre.readers for r in rs)
    lazy[0]  # opens HDF5 handles in this process before the fork: workers must open their own
    bs_lazy, bs_pre = DPTBatchSampler(lazy, 8, drop_last=False), DPTBatchSampler(pre, 8, drop_last=False)
    bs_lazy.set_epoch(1)
    bs_pre.set_epoch(1)
    loader = DataLoader(lazy, batch_sampler=bs_lazy, collate_fn=collate_groups, num_workers=2)
    got = list(loader)
    want = [collate_groups([pre[i] for i in idx]) for idx in bs_pre]
    assert len(got) == len(want) == 6
    for gb, wb in zip(got, want):
        assert [g.group for g in gb] == [g.group for g in wb]
        for g, w in zip(gb, wb):
            assert g.tasks == w.tasks
            for k in ("query_observation", "context_observations", "context_actions", "context_rewards",
                      "target_action"):
                assert torch.equal(getattr(g, k), getattr(w, k)), k


def test_collected_items_match_stored_rows(collected):
    """On the CLI-collected dataset (two groups): targets are stored demonstrator actions of the query's
    observation, and every context row is a stored transition of the item's own task."""
    ds = DPTDataset(collected.root, context_len=64, split=None, samples_per_epoch=40, seed=1)
    assert set(ds.groups) == {"point-goal", "linear-lqr"}
    hist = {t.name: read_history(t.files[0].path) for t in ds.tasks}
    for i in range(len(ds)):
        it = ds[i]
        h = hist[it["task"]]
        mean, std = ds.norm[it["task"]]
        scale = next(t.reward_scale for t in ds.tasks if t.name == it["task"])
        q = it["query_observation"] * std + mean
        rows = np.flatnonzero(np.abs(h["observation"] - q).max(1) < 1e-5)
        assert len(rows) >= 1
        assert any(np.allclose(it["target_action"], h["demonstrator_action"][r], atol=1e-6) for r in rows)
        for o, a, r in zip(it["context_observations"] * std + mean, it["context_actions"], it["context_rewards"]):
            j = np.flatnonzero(np.all(h["action"] == a, axis=1) & (np.abs(h["observation"] - o).max(1) < 1e-5))
            assert len(j) >= 1, "a context (obs, action) pair is not a stored transition of this task"
            assert np.any(np.abs(h["reward"][j] * scale - r) <= 1e-6 * max(1.0, abs(float(r))))


@pytest.mark.parametrize("queries", [1, 6])
def test_nearest_windows(handmade, ds_all, queries):
    """nearest_windows=1: the query is a transition of a span of nearest_span windows and the context is the
    span's L transitions nearest it (normalised), never itself, other episodes first and nearest first, each
    with its own action and reward; every query copy is that query. 0 is the default sampler, draw for draw."""
    span = 3
    ds = DPTDataset(handmade.root, context_len=L, split=None, samples_per_epoch=60, seed=7, preload=True,
                    nearest_windows=1.0, nearest_span=span, queries=queries)
    stats = {n: task_stats(h) for n, h in handmade.tasks.items()}
    same_eps = 0
    for i in range(len(ds)):
        it = ds[i]
        if queries > 1:
            assert (it["query_observation"] == it["query_observation"][0]).all()
            assert (it["target_action"] == it["target_action"][0]).all()
            it = {**it, "query_observation": it["query_observation"][0], "target_action": it["target_action"][0]}
        fid, qg, steps = trace(handmade, it, *stats[it["task"]])
        f = handmade.tasks[it["task"]].files[fid]
        ep = np.cumsum(f["step_num"] == 0) - 1
        mean, std = stats[it["task"]]
        _, _, gs = decode(unnorm(it["context_observations"], mean, std))
        d = ((it["context_observations"] - it["query_observation"]) ** 2).sum(1)
        same = ep[gs] == ep[qg]
        assert not np.any(same[:-1] > same[1:]), "an own-episode transition before another episode's"
        for block in (d[~same], d[same]):
            assert np.all(np.diff(block) >= -1e-5), "not nearest first"
        rng = np.random.default_rng([7, 0, i, 0x5A])  # the sample's own draws: its span, as sample() drew it
        rng.random()
        _, fi, _, ranges = ds.window(int(ds.plan[i]), rng, need=span * L + 1)
        assert fi.path.name == f["path"].name
        sp = np.concatenate([np.arange(a, b) for a, b in ranges])
        assert len(sp) == span * L + 1 and set(steps.tolist()) <= set(sp.tolist())
        rest = np.setdiff1d(sp, steps)
        if (~same).all():  # only other episodes chosen: nothing left of theirs is nearer
            rest = rest[ep[rest] != ep[qg]]
            rn = (f["observation"][rest] - mean) / (std + 1e-6)
            assert ((rn - it["query_observation"]) ** 2).sum(1).min() >= d.max() - 1e-4
        else:  # the other episodes ran out before the context was full
            assert (ep[rest] == ep[qg]).all()
            same_eps += 1
    assert same_eps < len(ds) / 2, same_eps
    same = DPTDataset(handmade.root, context_len=L, split=None, samples_per_epoch=600, seed=7, nearest_windows=0)
    for i in (0, 17, 599):
        a, b = same[i], ds_all[i]
        assert all(np.array_equal(a[k], b[k]) for k in a if k not in ("task", "group"))
    with pytest.raises(ValueError, match=r"nearest_windows.*\[0, 1\].*1.5"):
        DPTDataset(handmade.root, context_len=L, nearest_windows=1.5)
    with pytest.raises(ValueError, match=r"nearest_span.*>= 1.*0"):
        DPTDataset(handmade.root, context_len=L, nearest_windows=0.5, nearest_span=0)


def test_nearest_domains(handmade, ds_all):
    """nearest_domains: a task of a listed domain samples as with nearest_windows alone, any other task as with
    nearest_windows=0, draw for draw; unknown domains, or domains without a share, are errors that name them."""
    kw = dict(context_len=L, split=None, samples_per_epoch=600, seed=7, preload=True)
    near = DPTDataset(handmade.root, nearest_windows=1.0, **kw)
    only = DPTDataset(handmade.root, nearest_windows=1.0, nearest_domains=["handmade"], **kw)
    seen = set()
    for i in range(0, 600, 7):
        a = only[i]
        dom = next(t.domain for t in only.tasks if t.name == a["task"])
        b = (near if dom == "handmade" else ds_all)[i]
        assert all(np.array_equal(a[k], b[k]) for k in a if k not in ("task", "group")), (i, dom)
        seen.add(dom)
    assert seen == {"handmade", "mujoco"}
    with pytest.raises(ValueError, match=r"nearest_domains.*\['atari'\].*'handmade', 'mujoco'"):
        DPTDataset(handmade.root, context_len=L, nearest_windows=0.3, nearest_domains=["atari"])
    with pytest.raises(ValueError, match=r"nearest_domains=\['mujoco'\] needs nearest_windows > 0"):
        DPTDataset(handmade.root, context_len=L, nearest_domains=["mujoco"])


def _transform_of(plain, aug):
    """The (orthogonal matrix, signed permutation) that maps ``plain``'s context onto ``aug``'s, recovered from
    the context rows alone, so the query and the target can be checked against it."""
    x, y = (np.asarray(s["context_observations"], np.float64) for s in (plain, aug))
    q = np.linalg.lstsq(x, y, rcond=None)[0].T  # y = x @ q.T
    a, b = (np.asarray(s["context_actions"], np.float64) for s in (plain, aug))
    perm, sign = [], []
    for j in range(b.shape[1]):
        hits = [(k, s) for k in range(a.shape[1]) for s in (1.0, -1.0) if np.allclose(b[:, j], s * a[:, k])]
        assert len(hits) == 1, (j, hits)  # each new action dim is exactly one old dim, maybe negated
        perm.append(hits[0][0])
        sign.append(hits[0][1])
    assert sorted(perm) == list(range(a.shape[1]))
    return q, np.array(perm), np.array(sign)


@pytest.mark.parametrize("queries", [1, 4])
def test_augment_transforms_context_query_and_target_alike(handmade, queries):
    """augment=1: each sample is the plain sampler's sample seen through one orthogonal map of its normalised
    observations and one signed permutation of its actions, the same for context, query and target, drawn
    anew for every sample; rewards, tasks and the window itself are untouched."""
    kw = dict(context_len=L, split=None, samples_per_epoch=600, seed=7, preload=True, queries=queries)
    plain, aug = DPTDataset(handmade.root, **kw), DPTDataset(handmade.root, augment=1.0, **kw)
    maps = {}
    for i in range(0, 600, 13):
        p, a = plain[i], aug[i]
        assert p["task"] == a["task"] and p["group"] == a["group"]
        np.testing.assert_array_equal(p["context_rewards"], a["context_rewards"])
        for k in ("query_observation", "context_observations", "target_action", "context_actions"):
            assert a[k].shape == p[k].shape and a[k].dtype == np.float32
        q, perm, sign = _transform_of(p, a)
        np.testing.assert_allclose(q @ q.T, np.eye(len(q)), atol=1e-4)  # orthogonal
        assert not np.allclose(q, np.eye(len(q)), atol=1e-2)
        np.testing.assert_allclose(a["query_observation"], p["query_observation"] @ q.T, rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(np.linalg.norm(a["context_observations"], axis=-1),
                                   np.linalg.norm(p["context_observations"], axis=-1), rtol=1e-5)
        np.testing.assert_array_equal(a["target_action"], p["target_action"][..., perm] * sign)
        np.testing.assert_array_equal(np.sort(np.abs(a["target_action"]), -1), np.sort(np.abs(p["target_action"]), -1))
        maps.setdefault(a["task"], []).append(q)
    for qs in maps.values():  # a fresh transform per sample, not one per task
        assert len(qs) < 2 or not np.allclose(qs[0], qs[1], atol=1e-3)


def test_augment_off_is_the_default_sampler_draw_for_draw(handmade, ds_all):
    """augment=0 (and a domain list that leaves a task out) draws nothing: those samples are the default
    sampler's, bit for bit, so every existing run stays as it was."""
    off = DPTDataset(handmade.root, context_len=L, split=None, samples_per_epoch=600, seed=7, augment=0.0)
    only = DPTDataset(handmade.root, context_len=L, split=None, samples_per_epoch=600, seed=7, preload=True,
                      augment=1.0, augment_domains=["handmade"])
    seen = set()
    for i in range(0, 600, 7):
        a, b, c = off[i], ds_all[i], only[i]
        assert all(np.array_equal(a[k], b[k]) for k in a if k not in ("task", "group")), i
        dom = next(t.domain for t in only.tasks if t.name == c["task"])
        same = all(np.array_equal(c[k], b[k]) for k in c if k not in ("task", "group"))
        assert same == (dom != "handmade"), (i, dom)
        np.testing.assert_array_equal(c["context_rewards"], b["context_rewards"])
        seen.add(dom)
    assert seen == {"handmade", "mujoco"}


def test_augment_share_and_errors(handmade, ds_all):
    half = DPTDataset(handmade.root, context_len=L, split=None, samples_per_epoch=600, seed=7, preload=True,
                      augment=0.5)
    changed = [not np.array_equal(half[i]["context_observations"], ds_all[i]["context_observations"])
               for i in range(0, 600, 3)]
    assert np.mean(changed) == pytest.approx(0.5, abs=0.12)
    with pytest.raises(ValueError, match=r"augment is a share.*1.5"):
        DPTDataset(handmade.root, context_len=L, augment=1.5)
    with pytest.raises(ValueError, match=r"augment_domains=\['mujoco'\] needs augment > 0"):
        DPTDataset(handmade.root, context_len=L, augment_domains=["mujoco"])
    with pytest.raises(ValueError, match=r"augment_domains.*\['atari'\].*'handmade', 'mujoco'"):
        DPTDataset(handmade.root, context_len=L, split=None, augment=0.3, augment_domains=["atari"])
