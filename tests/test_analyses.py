"""flowdpt analyze: the entropy estimator on distributions with known entropy, the sweep grid, and the
three analyses end to end on the tiny checkpoint, with the report rebuilt from its JSON alone."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from flowdpt.evaluation.analyses import kde_entropy, sweep_sizes


@pytest.mark.parametrize("sigma", [0.1, 1.0, 3.0])
def test_kde_entropy_of_gaussians(sigma):
    x = np.random.default_rng(0).normal(0.0, sigma, size=(2000, 1))
    assert kde_entropy(x) == pytest.approx(0.5 * math.log(2 * math.pi * math.e * sigma ** 2), abs=0.05)


def test_kde_entropy_in_two_dimensions_and_of_a_uniform():
    rng = np.random.default_rng(1)
    cov = np.array([[1.0, 0.6], [0.6, 2.0]])
    x = rng.multivariate_normal([0, 0], cov, size=3000)
    assert kde_entropy(x) == pytest.approx(math.log(2 * math.pi * math.e) + 0.5 * math.log(np.linalg.det(cov)),
                                           abs=0.08)
    assert kde_entropy(rng.uniform(0, 2, size=(3000, 1))) == pytest.approx(math.log(2.0), abs=0.1)
    with pytest.raises(ValueError, match="at least 3"):
        kde_entropy(np.zeros((2, 1)))


def test_sweep_sizes():
    assert sweep_sizes(64) == [0, 1, 2, 4, 8, 16, 32, 64]
    assert sweep_sizes(48) == [0, 1, 2, 4, 8, 16, 32, 48]


def test_analyze_end_to_end_and_the_report_from_json_alone(run_cli, tiny_run, tmp_path):
    out = tmp_path / "an"
    p = run_cli(["analyze", tiny_run.ckpt, "--out", out, "--tasks", "point-goal/angle-004.5",
                 "--train-tasks", "point-goal/angle-000.0", "--episodes", 2, "--seeds", 2], timeout=600)
    assert "prompt-sweep:" in p.stdout and "belief:" in p.stdout
    sweep = json.loads((out / "prompt-sweep.json").read_text())
    assert sweep["sizes"] == [0, 1, 2, 4, 8, 16, 32]
    assert set(sweep["families"]["point-goal"]["curve"]) == {str(k) for k in sweep["sizes"]}
    online = json.loads((out / "online.json").read_text())
    assert set(online["curves"]) == {"point-goal / train", "point-goal / test"}
    assert "point-goal" in online["prompted_vs_online"]
    bel = json.loads((out / "belief.json").read_text())
    t = bel["tasks"]["point-goal/angle-004.5"]
    assert bel["sizes"] == [0, 10, 32] and len(t["queries"]) == 4
    assert all(len(q["by_size"]["10"]["actions"]) == 100 for q in t["queries"])
    report = (out / "report.md").read_text()
    for needle in ("## Prompt-size sweep", "## Online curves", "## Action-belief contraction", "prompted vs online"):
        assert needle in report
    pngs = ["prompt_sweep.png", "online_curves.png", "belief_entropy.png", "belief_kde.png"]
    for f in pngs + ["report.md"]:
        (out / f).unlink()
    run_cli(["analyze-report", out])
    assert (out / "report.md").read_text() == report
    assert all((out / f).stat().st_size > 5000 for f in pngs)
