"""Index-build and sampling benchmark on 10M synthetic transitions (not a test).

Writes synthetic learning histories (default 20 files x 500k transitions, uneven episode lengths, obs_dim 17,
act_dim 6) with ``flowdpt.data.format.write_history`` into a temp dir, then times

  (a) the cold index build: ``flowdpt.data.catalog.scan`` and ``DPTDataset`` construction with the cache off;
  (b) the warm build, from the index cache (``$FLOWDPT_CACHE``, pointed at a temp dir here);
  (c) sampling throughput, items/s at context_len 1024, reading lazily from HDF5 and from RAM (preload).

Usage: ``nice -n 19 python benchmarks/index_build.py [--files 20] [--length 500000] [--keep DIR]``
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def write_dataset(root: Path, files: int, length: int, obs_dim: int, act_dim: int, files_per_task: int,
                  seed: int = 0) -> int:
    from flowdpt.data.format import write_history
    rng = np.random.default_rng(seed)
    total = 0
    for k in range(files):
        task = k // files_per_task
        d = root / "bench" / f"task-{task:02d}"
        d.mkdir(parents=True, exist_ok=True)
        # uneven episodes: lengths 20..2000, the last one cut by the end of the file
        lens = rng.integers(20, 2001, size=length // 20 + 1)
        lens = lens[: int(np.searchsorted(np.cumsum(lens), length)) + 1]
        starts = np.concatenate([[0], np.cumsum(lens)[:-1]])
        step = (np.arange(length) - np.repeat(starts, lens)[:length]).astype(np.int32)
        obs = rng.standard_normal((length, obs_dim), dtype=np.float32)
        act = rng.uniform(-1, 1, (length, act_dim)).astype(np.float32)
        rew = rng.standard_normal(length, dtype=np.float32)
        demo = rng.uniform(-1, 1, (length, act_dim)).astype(np.float32)
        write_history(d / f"history-{k % files_per_task:03d}.h5", obs, act, rew, step, demo)
        total += length
        meta_p = d / f"{d.name}.json"
        if not meta_p.exists():
            meta_p.write_text(json.dumps({
                "task_name": f"bench/task-{task:02d}", "observation_shape": {"proprio": [obs_dim]},
                "action_dim": act_dim, "action_type": "continuous", "group_name": "bench",
                "obs_mean": [0.0] * obs_dim, "obs_std": [1.0] * obs_dim, "episode_sparsity": 1.0}))
    return total


CPU: dict[str, float] = {}


def timed(fn, label: str = ""):
    """Run ``fn``; return (result, wall seconds). This process's CPU seconds go to CPU[label]: on a shared,
    loaded machine wall time overstates the cost, so both are printed."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    CPU[label] = time.process_time() - c0
    return out, time.perf_counter() - t0


def throughput(ds, seconds: float, max_items: int) -> tuple[float, float, int]:
    """(items per wall second, items per CPU second, items)."""
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while n < max_items and time.perf_counter() - t0 < seconds:
        ds[n % len(ds)]
        n += 1
    return n / (time.perf_counter() - t0), n / max(time.process_time() - c0, 1e-9), n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--files", type=int, default=20)
    ap.add_argument("--length", type=int, default=500_000)
    ap.add_argument("--files-per-task", type=int, default=2)
    ap.add_argument("--obs-dim", type=int, default=17)
    ap.add_argument("--act-dim", type=int, default=6)
    ap.add_argument("--context-len", type=int, default=1024)
    ap.add_argument("--sample-seconds", type=float, default=10.0)
    ap.add_argument("--keep", help="write the data here and keep it (default: a temp dir, removed after)")
    a = ap.parse_args()

    work = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="flowdpt-bench-"))
    cache = Path(tempfile.mkdtemp(prefix="flowdpt-bench-cache-"))
    os.environ["FLOWDPT_CACHE"] = str(cache)  # before flowdpt reads it; never touch ~/.cache
    from flowdpt.data import DPTDataset
    from flowdpt.data.catalog import scan
    try:
        root = work / "data"
        if not (root / "bench").exists():
            total, dt = timed(lambda: write_dataset(root, a.files, a.length, a.obs_dim, a.act_dim, a.files_per_task))
            size = sum(p.stat().st_size for p in root.rglob("*.h5"))
            print(f"wrote {total:,} transitions in {a.files} files ({size / 2**30:.2f} GiB) in {dt:.1f} s")
        from flowdpt.tasks import all_tasks
        all_tasks()  # load the task catalog (names are looked up during a scan) outside the timings
        tasks, dt_scan_cold = timed(lambda: scan(root, use_cache=False), "scan_cold")
        total = sum(t.transitions for t in tasks)
        episodes = sum(t.episodes for t in tasks)
        print(f"dataset: {len(tasks)} tasks, {sum(len(t.files) for t in tasks)} files, {episodes:,} episodes, "
              f"{total:,} transitions")
        print(f"(a) cold index build, cache off: scan {dt_scan_cold:.2f} s wall, {CPU['scan_cold']:.2f} s CPU "
              f"({total / dt_scan_cold / 1e6:.1f} M transitions/s wall)")
        _, dt_ds_cold = timed(lambda: DPTDataset(root, context_len=a.context_len, use_cache=False, preload=False),
                              "ds_cold")
        print(f"    DPTDataset(context_len={a.context_len}, use_cache=False, preload=False): {dt_ds_cold:.2f} s wall, "
              f"{CPU['ds_cold']:.2f} s CPU")
        _, dt_fill = timed(lambda: scan(root, use_cache=True), "fill")
        _, dt_scan_warm = timed(lambda: scan(root, use_cache=True), "scan_warm")
        ds, dt_ds_warm = timed(lambda: DPTDataset(root, context_len=a.context_len, use_cache=True, preload=False),
                               "ds_warm")
        print(f"(b) warm (cached) build: scan {dt_scan_warm:.3f} s wall ({CPU['scan_warm']:.3f} s CPU), "
              f"DPTDataset {dt_ds_warm:.3f} s wall ({CPU['ds_warm']:.3f} s CPU); the first cached scan, which "
              f"writes the cache, took {dt_fill:.2f} s")
        # First touch: each process (each DataLoader worker) opens every file and parses its group layout once.
        _, dt_open = timed(lambda: [r._open() for rs in ds.readers for r in rs], "open")
        print(f"    first open of the {sum(len(rs) for rs in ds.readers)} HDF5 files in a process (once per "
              f"worker): {dt_open:.2f} s wall, {CPU['open']:.2f} s CPU")
        rate_lazy, cpu_lazy, n_lazy = throughput(ds, a.sample_seconds, 100_000)
        print(f"(c) sampling, context_len {a.context_len}, preload=False (HDF5): {rate_lazy:,.0f} items/s wall, "
              f"{cpu_lazy:,.0f} items per CPU second ({n_lazy} items, one process)")
        pre, dt_pre = timed(lambda: DPTDataset(root, context_len=a.context_len, use_cache=True, preload=True), "pre")
        rate_pre, cpu_pre, n_pre = throughput(pre, a.sample_seconds, 200_000)
        print(f"    sampling, context_len {a.context_len}, preload=True (RAM; loading took {dt_pre:.1f} s wall, "
              f"{CPU['pre']:.1f} s CPU): {rate_pre:,.0f} items/s wall, {cpu_pre:,.0f} items per CPU second "
              f"({n_pre} items, one process)")
    finally:
        shutil.rmtree(cache, ignore_errors=True)
        if not a.keep:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
