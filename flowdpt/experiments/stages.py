"""The experiments' one stage runner, and what the experiments share. ``stages.json`` records the inputs a stage's
outputs are made from before it runs, and their fingerprint once it finishes. A rerun skips a done stage whose
inputs match (while its outputs exist) and reruns an unfinished one, which resumes from what it finds; a stage
whose inputs changed has its stale outputs dropped and reruns, or, with no rule for that, the run is refused. A
stage without inputs (the report) always runs. ``timings.json`` keeps each stage's wall time, summed over runs."""
from __future__ import annotations

import hashlib
import json
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Collection, Iterator, Sequence

from ..data.format import write_json_atomic
from ..errors import FlowDPTError

RECORD = "stages.json"    # per stage: the inputs its outputs were made with; "done": the finished ones' fingerprints
TIMINGS = "timings.json"  # per stage: wall seconds over every run


@dataclass
class Stage:
    """One step of an experiment. ``--stage`` selects by ``kind``, the name's first word ("train flow")."""
    name: str
    run: Callable[[], Any]                  # resumes from what it finds; returns False when not finished (a shard)
    inputs: dict[str, Any] | None = None    # what its outputs are made from (with what it reads); None: always runs
    outputs: Sequence[Path] = ()            # what it leaves: a done stage is skipped only while they exist
    redo: Callable[[], None] | None = None  # drops the outputs changed inputs make stale; None: a change is refused
    redone: str = "again"                   # how its rerun after a change is announced ("from scratch")
    say: str = ""                           # printed as "[name] say" when it starts

    @property
    def kind(self) -> str:
        return self.name.split()[0]


def _plain(x: Any) -> Any:
    """``x`` as it comes back from JSON (tuples as lists, paths as strings), so a record compares equal."""
    return json.loads(json.dumps(x, default=str))


def fingerprint(inputs: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(_plain(inputs), sort_keys=True).encode()).hexdigest()


def flat(prefix: str, d: Any, ignored: Collection[str] = ()) -> dict[str, Any]:
    """The leaves of ``d`` as ``{prefix.key.subkey: value}`` (a change names its field) but the ``ignored`` keys."""
    out: dict[str, Any] = {}
    def walk(rel: str, v: Any) -> None:
        if isinstance(v, dict) and v:
            for k, x in v.items():
                walk(f"{rel}.{k}" if rel else str(k), x)
        elif rel not in ignored:
            out[f"{prefix}.{rel}" if rel else prefix] = v
    walk("", d)
    return out


def differences(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """``field: old -> new`` for every field that differs (``(none)`` where one side lacks it)."""
    return [f"{k}: {old.get(k, '(none)')} -> {new.get(k, '(none)')}" for k in sorted(set(old) | set(new))
            if k not in old or k not in new or old[k] != new[k]]


def plan_reruns(out: Path, recorded: dict[str, Any] | None, current: dict[str, dict], requested: Sequence[str],
                order: Sequence[str], noun: str = "recipe") -> dict[str, list[str]]:
    """{stale stage: changed fields} among ``requested``; refuses one whose inputs come from a stale unrequested one."""
    recorded = recorded or {}
    stale = {s: differences(recorded[s], current[s]) for s in order
             if s in recorded and s in current and recorded[s] != current[s]}
    for s in requested:
        u = next((u for u in order[:order.index(s)] if u in stale and u not in requested), None)
        if u is not None:
            raise FlowDPTError(f"{out}: the {noun}'s {u} inputs changed since that stage ran "
                               f"({'; '.join(stale[u][:4])}); run the {u.split()[0]} stage before {s.split()[0]} "
                               "(or every stage)")
    return {s: d for s, d in stale.items() if s in requested}


class Runner:
    """Runs the stages asked for, in order. ``noun``: where inputs come from (messages); ``record``: the record
    of a folder without ``stages.json``; ``every``: seconds between writes of a running stage's time."""

    def __init__(self, out: str | Path, stages: Sequence[Stage], *, noun: str = "command",
                 record: dict[str, Any] | None = None, every: float = 15.0):
        self.out, self.stages, self.noun, self.every = Path(out), list(stages), noun, every
        self.by_name = {s.name: s for s in self.stages}
        self.current = {s.name: _plain(s.inputs) for s in self.stages if s.inputs is not None}
        path = self.out / RECORD
        try:
            found = json.loads(path.read_text()) if path.exists() else record or {}
            if not (isinstance(found, dict) and all(isinstance(v, dict) for v in found.values())):
                raise ValueError("expected an object of objects")
        except ValueError as e:
            raise FlowDPTError(f"{path}: cannot be read as the record of this folder's stages ({e}); expected "
                               f"the file flowdpt wrote, or use another --out") from None
        self.recorded: dict[str, Any] = _plain(found)
        self.requested: list[str] = []
        self.stale: dict[str, list[str]] = {}
        self.started = False

    def plan(self, kinds: Sequence[str] | None = None) -> dict[str, list[str]]:
        """Reads only, so every DDP rank agrees: picks the stages of ``kinds`` (None: all); returns {stale one: its
        changed fields}; refuses (one line) an unknown kind and a change no stage rule can redo."""
        known = list(dict.fromkeys(s.kind for s in self.stages))
        bad = [k for k in kinds or () if k not in known]
        if bad:
            raise FlowDPTError(f"unknown stage(s) {bad}; expected some of {', '.join(known)}")
        self.requested = [s.name for s in self.stages if kinds is None or s.kind in kinds]
        self.stale = plan_reruns(self.out, self.recorded, self.current, self.requested, list(self.by_name), self.noun)
        for name, diffs in self.stale.items():
            if self.by_name[name].redo is None:
                raise FlowDPTError(f"{self.out}: the {self.noun}'s {name} inputs changed since that stage ran "
                                   f"({'; '.join(diffs[:4])}); its outputs cannot be redone in place, so use another "
                                   f"--out (or remove {self.out})")
        return self.stale

    def done(self, name: str) -> bool:
        """Finished with the inputs it has now, its outputs still there."""
        st, marks = self.by_name[name], self.recorded.get("done", {})
        return (st.inputs is not None and name not in self.stale and marks.get(name) == fingerprint(st.inputs)
                and all(Path(p).exists() for p in st.outputs))

    def start(self) -> None:
        """Drop what changed inputs make stale, then record the new inputs (a kill in between: the next run redoes)."""
        if self.stale:
            fields = sorted({f.split(":")[0] for d in self.stale.values() for f in d})
            redo = [f"{s} {self.by_name[s].redone}" for s in self.stale]
            redo += [s for s in self.requested if self.by_name[s].inputs is None]
            print(f"{self.noun} changed since {self.out} was made ({', '.join(fields[:6])}"
                  f"{', ...' if len(fields) > 6 else ''}): rerunning {', '.join(redo)}", flush=True)
            for s in self.stale:
                self.by_name[s].redo()
        old = self.recorded
        self.recorded = {**{k: v for k, v in old.items() if k != "done"},
                         **{s: self.current[s] for s in self.requested if s in self.current},
                         "done": {k: v for k, v in old.get("done", {}).items() if k not in self.stale}}
        self.out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.out / RECORD, self.recorded)
        self.started = True

    def run(self, kinds: Sequence[str] | None = None) -> None:
        """Run the stages of ``kinds`` (all when None; those ``plan`` picked if it ran), ``start`` first."""
        if not self.requested:
            self.plan(kinds)
        if not self.started:
            self.start()
        tpath = self.out / TIMINGS
        timings = json.loads(tpath.read_text()) if tpath.exists() else {"stages": {}, "runs": []}
        this_run: dict[str, float] = {}
        for name in self.requested:
            st = self.by_name[name]
            if self.done(name):
                print(f"[{name}] done already, with these inputs", flush=True)
                continue
            if st.say:
                print(f"[{name}] {st.say}", flush=True)
            # the running stage's time on disk every few seconds: a killed run loses at most that much of it
            base = timings["stages"].get(name, 0.0)
            def snapshot(t: float, name: str = name, base: float = base) -> None:
                write_json_atomic(tpath, {**timings, "stages": {**timings["stages"], name: base + t},
                                          "runs": timings["runs"] + [{**this_run, name: t}], "running": name})
            with heartbeat(snapshot, self.every) as elapsed:
                finished = st.run() is not False
            this_run[name] = elapsed()
            timings["stages"][name] = base + this_run[name]
            write_json_atomic(tpath, {**timings, "runs": timings["runs"] + [this_run]})
            print(f"[{name}] {this_run[name] / 60:.1f} min (all runs of this stage: "
                  f"{timings['stages'][name] / 60:.1f} min)", flush=True)
            if not finished:
                break
            if st.inputs is not None:
                self.recorded["done"][name] = fingerprint(st.inputs)
                write_json_atomic(self.out / RECORD, self.recorded)
        timings["runs"].append(this_run)
        write_json_atomic(tpath, timings)


@contextmanager
def heartbeat(beat: Callable[[float], None], every: float) -> Iterator[Callable[[], float]]:
    """Calls ``beat(seconds so far)`` every ``every`` seconds while the block runs; gives the elapsed time."""
    t0, stop = time.perf_counter(), threading.Event()
    def loop() -> None:
        while not stop.wait(every):
            beat(time.perf_counter() - t0)
    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    try:
        yield lambda: time.perf_counter() - t0
    finally:
        stop.set()
        thread.join()


# ------------------------------------------------------------------------------- what experiments share
def stage_seconds(out: Path) -> dict[str, float]:
    """Wall seconds per stage over every run, but the report's: the report shows them and cannot know its own."""
    path = out / TIMINGS
    return {k: v for k, v in (json.loads(path.read_text())["stages"] if path.exists() else {}).items() if k != "report"}


def collect_families(families: Sequence[str], root: Path, episodes: int, seed: int,
                     progress: bool = True) -> list[dict]:
    """CND histories of every task of ``families`` into ``root`` (complete tasks are skipped); collect's rows."""
    from ..collection import CollectConfig, collect
    return collect(",".join(f"{f}/*" for f in families), root, CollectConfig(episodes=episodes, seed=seed),
                   progress=progress)


def final_checkpoint(cfg) -> Path:
    """Where a finished run of ``cfg`` leaves its last checkpoint."""
    return Path(cfg.out_dir) / "checkpoints" / f"step-{cfg.steps:07d}"


def evaluate(checkpoint: str | Path, jobs: Sequence, folder: Path, **kw: Any) -> list[dict]:
    """Run the evaluation jobs on a CPU (those done are skipped) and return their records."""
    from ..evaluation.jobs import load_records, run_jobs
    run_jobs(checkpoint, jobs, folder, device="cpu", **kw)
    return load_records(folder, jobs)
