"""``flowdpt eval``'s results: the checkpoint's tasks a pattern selects, and results.json with its summary and
plot. The jobs themselves run through ``jobs.run_jobs``, the one evaluation path (rollouts: ``rollout.py``)."""
from __future__ import annotations

import fnmatch
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import remove_temps
from ..data.format import write_json_atomic
from ..errors import FlowDPTError
from .scores import aggregate, group_records


def select_checkpoint_tasks(metadata: dict[str, dict], patterns: str) -> list[str]:
    pats = [p.strip() for p in patterns.split(",") if p.strip()]
    out = [name for name, m in sorted(metadata.items()) if any(
        p in ("train", "test") and m.get("split") == p or p == "all" or fnmatch.fnmatchcase(name, p) for p in pats)]
    if not out:
        raise FlowDPTError(f"--tasks {patterns!r} matches no task in the checkpoint "
                           f"(it has {', '.join(sorted(metadata)[:4])}, ...)")
    return out


def _offline_runs(records: list[dict]) -> list[dict]:
    """One record per (task, seed, prompt size): episodes of one seed are averaged, not counted as runs."""
    by: dict[tuple, list[dict]] = {}
    for r in records:
        by.setdefault((r["task"], r["seed"], r["prompt_size"]), []).append(r)
    return [{**rs[0], "episode": 0, "raw": float(np.mean([x["raw"] for x in rs])),
             "normalized": float(np.mean([x["normalized"] for x in rs]))} for rs in by.values()]


def summarize(records: list[dict], mode: str, seed: int = 0) -> dict[str, Any]:
    x = "episode" if mode == "online" else "prompt_size"
    recs = records if mode == "online" else _offline_runs(records)
    out: dict[str, Any] = {"overall": aggregate(recs, x=x, seed=seed).to_dict()}
    for by in ("family", "split"):
        out[f"by_{by}"] = {k: aggregate(rs, x=x, seed=seed).to_dict() for k, rs in group_records(recs, by).items()}
    return out


def write_results(out_dir: str | Path, records: list[dict], mode: str, config: dict[str, Any]) -> dict[str, Any]:
    """results.json and the PNG plot (IQM vs episode online, vs prompt size offline), per family."""
    from .plots import plot_offline, plot_online
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    remove_temps(out, {"results.json"})  # a killed write's temp file; shards never write results.json
    summary = summarize(records, mode)
    res = {"config": config, "mode": mode, "summary": summary, "records": records, "time": time.time()}
    write_json_atomic(out / "results.json", res, indent=1)
    x = "episode" if mode == "online" else "prompt_size"
    recs = records if mode == "online" else _offline_runs(records)
    curves = {fam: aggregate(rs, x=x).curve for fam, rs in group_records(recs, "family").items()}
    (plot_online if mode == "online" else plot_offline)(curves, out / f"{mode}.png")
    return res
