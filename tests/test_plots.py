"""The eval plots write readable PNGs without touching matplotlib's global (pyplot) state."""
import json
import subprocess
import sys

import numpy as np
import pytest
from matplotlib.image import imread

from flowdpt.evaluation import IQMResult, ScoreError, aggregate, plot_offline, plot_online

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _curve(xs, level, rng):
    out = {}
    for x in xs:
        m = level(x) + rng.normal(0, 0.1)
        out[x] = IQMResult(iqm=m, low=m - 0.05, high=m + 0.07, n_runs=4, n_tasks=6)
    return out


def _check_png(path, figsize, dpi):
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    assert len(data) > 5000                                     # lines, text and bands, not a blank canvas
    img = imread(path)
    assert img.shape == (round(figsize[1] * dpi), round(figsize[0] * dpi), 4)
    assert img[..., :3].std() > 0.05                            # not a single colour


def test_plot_online_writes_png(tmp_path):
    rng = np.random.default_rng(0)
    curves = {"held-out": _curve(range(1, 11), lambda e: 0.1 * e, rng),
              "train": _curve(range(1, 11), lambda e: 0.9, rng)}
    out = plot_online(curves, tmp_path / "sub" / "online.png", title="Online", dpi=100, figsize=(6.0, 4.0))
    assert out == tmp_path / "sub" / "online.png"              # parent folders are created
    _check_png(out, (6.0, 4.0), 100)


def test_plot_offline_writes_png_log2(tmp_path):
    rng = np.random.default_rng(1)
    curves = {"point_goal": _curve([16, 64, 256, 1024], lambda p: np.log2(p) / 10, rng),
              "lqr": _curve([16, 128, 1024], lambda p: 0.8, rng)}
    out = plot_offline(curves, tmp_path / "offline.png")
    _check_png(out, (6.4, 4.2), 120)


def test_plots_accept_aggregate_and_json_rows(tmp_path):
    recs = [{"task": f"t{t}", "seed": s, "episode": e, "normalized": e / 5 + 0.05 * t}
            for t in range(3) for s in range(2) for e in range(1, 6)]
    agg = aggregate(recs, n_boot=50, ci=0.9)
    from_json = {row["episode"]: row for row in json.loads(json.dumps(agg.to_dict()))["curve"]}
    out = plot_online({"aggregate": agg, "from results.json": from_json}, tmp_path / "a.png")
    _check_png(out, (6.4, 4.2), 120)
    single = plot_offline({"one size": {256: agg.curve[1]}}, tmp_path / "b.png")   # one point still plots
    _check_png(single, (6.4, 4.2), 120)


def test_plot_errors(tmp_path):
    with pytest.raises(ScoreError, match="nothing to plot"):
        plot_online({}, tmp_path / "x.png")
    with pytest.raises(ScoreError, match="'empty' has no points"):
        plot_online({"empty": {}}, tmp_path / "x.png")
    r = IQMResult(0.5, 0.4, 0.6, 1, 1)
    with pytest.raises(ScoreError, match="positive"):
        plot_offline({"a": {0: r, 4: r}}, tmp_path / "x.png")
    with pytest.raises(ScoreError, match="expected an IQMResult"):
        plot_online({"a": {1: 0.5}}, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_no_pyplot_and_no_backend_change(tmp_path):
    """Importing flowdpt.evaluation loads no matplotlib; plotting never imports pyplot or picks a backend."""
    code = f"""
import sys
import flowdpt.evaluation as ev
assert "matplotlib" not in sys.modules, "import flowdpt.evaluation pulled in matplotlib"
import matplotlib
def backend():  # read the raw setting: rcParams["backend"] itself would resolve (and import pyplot)
    return dict.__getitem__(matplotlib.rcParams, "backend")
before = backend()
r = ev.IQMResult(0.5, 0.4, 0.6, 1, 1)
ev.plot_online({{"a": {{1: r, 2: r}}}}, {str(tmp_path / "p.png")!r})
ev.plot_offline({{"a": {{8: r, 16: r}}}}, {str(tmp_path / "q.png")!r})
assert "matplotlib.pyplot" not in sys.modules, "plotting imported pyplot"
assert backend() == before, "plotting changed the backend"
print("ok")
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "ok"
