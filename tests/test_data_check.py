"""``flowdpt data check``: good datasets pass with the right counts; each bad input gets one clear line."""
import json
import shutil

import h5py
import numpy as np

from flowdpt import cli
from flowdpt.data.check import check_dataset
from flowdpt.data.format import write_history

from conftest import encode, episode_steps


def make_task(root, name, n=300, files=1, seed=0, group="g1", od=3, ad=2, group_size=100):
    d = root / name
    d.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    for k in range(files):
        a = encode(1, k, n, od, ad, episode_steps(n, rng), rng)
        write_history(d / f"h{k}.h5", a["observation"], a["action"], a["reward"], a["step_num"],
                      a["demonstrator_action"], group_size=group_size)
    (d / f"{d.name}.json").write_text(json.dumps({
        "task_name": f"test/{name}", "observation_shape": {"proprio": [od]}, "action_dim": ad,
        "action_type": "continuous", "group_name": group}))
    return d


def run_check(capsys, *args):
    rc = cli.main(["data", "check", *map(str, args)])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_good_datasets_pass_with_counts(collected, handmade, capsys):
    rep = check_dataset(handmade.root)
    assert rep["ok"], rep["errors"]
    n_files = sum(len(t.files) for t in handmade.tasks.values())
    n_trans = sum(len(f["reward"]) for t in handmade.tasks.values() for f in t.files)
    n_eps = sum(int((f["step_num"] == 0).sum()) for t in handmade.tasks.values() for f in t.files)
    assert (rep["tasks"], rep["groups"], rep["files"], rep["transitions"], rep["episodes"]) == \
        (4, 2, n_files, n_trans, n_eps)
    rc, out, err = run_check(capsys, handmade.root)
    assert rc == 0 and err == ""
    assert f"OK: 4 tasks, 2 groups, {n_files} files, {n_eps} episodes, {n_trans} transitions, 0 error(s)" in out
    assert "Hopper-v4" in out and "hopper_v4" in out
    rc, out, _ = run_check(capsys, collected.root, "--json")
    rep = json.loads(out)
    assert rc == 0 and rep["ok"] and rep["tasks"] == 5 and rep["groups"] == 2 and rep["files"] == 5
    assert rep["episodes"] == 5 * collected.episodes
    from flowdpt.tasks import get_task
    assert rep["transitions"] == collected.episodes * sum(get_task(n).episode_length for n in collected.tasks)


def test_no_metadata_names_the_dir(tmp_path, capsys):
    d = make_task(tmp_path / "ds", "a")
    make_task(tmp_path / "ds", "b")
    (d / "a.json").unlink()
    rc, out, err = run_check(capsys, tmp_path / "ds")
    assert rc == 1
    lines = err.strip().splitlines()
    assert lines == [f"error: {d}: no metadata file a.json"]
    assert out.strip().splitlines()[-1].startswith("FAILED: 1 tasks")
    # the json report says the same, and still exits 1
    rc, out, _ = run_check(capsys, tmp_path / "ds", "--json")
    rep = json.loads(out)
    assert rc == 1 and not rep["ok"] and rep["errors"] == [f"{d}: no metadata file a.json"]


def test_empty_or_missing_dir(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    rc, _, err = run_check(capsys, tmp_path / "empty")
    assert rc == 1 and f"{tmp_path / 'empty'}: no task directories found" in err
    rc, _, err = run_check(capsys, tmp_path / "nowhere")
    assert rc == 1 and f"{tmp_path / 'nowhere'}: dataset directory does not exist" in err


def test_mismatched_lengths_name_file_and_key(tmp_path, capsys):
    d = make_task(tmp_path / "ds", "a", files=2)
    bad = d / "h1.h5"
    with h5py.File(bad, "r+") as f:
        r = f["100-199"]["reward"][()]
        del f["100-199"]["reward"]
        f["100-199"].create_dataset("reward", data=r[:93])
    rc, out, err = run_check(capsys, tmp_path / "ds")
    assert rc == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1, lines  # one line for the one bad file; h0.h5 is fine
    assert lines[0] == f"error: {bad}: group '100-199': 'reward' has 93 rows, but the group name says 100"


def test_nan_observation_names_file_and_first_step(tmp_path, capsys):
    d = make_task(tmp_path / "ds", "a", n=400)
    make_task(tmp_path / "ds", "b", n=400, seed=1)
    bad = d / "h0.h5"
    with h5py.File(bad, "r+") as f:
        x = f["100-199"]["proprio_observation"]
        v = x[()]
        v[37, 1] = np.nan   # global step 137
        v[80, 0] = np.nan   # global step 180
        x[...] = v
    rc, out, err = run_check(capsys, tmp_path / "ds")
    assert rc == 1
    (line,) = err.strip().splitlines()
    assert line.startswith(f"error: {bad}: observation")
    assert "NaN" in line and "first at step 137" in line and "2 NaN" in line
    assert out.strip().splitlines()[-1].startswith("FAILED: 1 tasks")  # task b still counted


def test_nan_in_demonstrator_action_and_inf_reward(tmp_path):
    d = make_task(tmp_path / "ds", "a", n=250)
    with h5py.File(d / "h0.h5", "r+") as f:
        v = f["200-249"]["demonstrator_action"][()]
        v[5, 0] = np.nan
        f["200-249"]["demonstrator_action"][...] = v
    rep = check_dataset(tmp_path / "ds")
    assert not rep["ok"] and len(rep["errors"]) == 1
    assert "demonstrator_action" in rep["errors"][0] and "first at step 205" in rep["errors"][0]
    e = make_task(tmp_path / "ds2", "b", n=250)
    with h5py.File(e / "h0.h5", "r+") as f:
        v = f["0-99"]["reward"][()]
        v[3] = np.inf
        f["0-99"]["reward"][...] = v
    (err,) = check_dataset(tmp_path / "ds2")["errors"]
    assert str(e / "h0.h5") in err and "reward" in err and "first at step 3" in err


def test_other_faults_one_line_each(tmp_path):
    root = tmp_path / "ds"
    a = make_task(root, "a")
    b = make_task(root, "b")
    c = make_task(root, "c")
    dd = make_task(root, "d")
    (a / "h0.h5").write_bytes(b"not hdf5 at all")                 # unreadable file
    (b / "b.json").write_text("{not json")                       # broken metadata
    (c / "h9.h5.partial").write_bytes(b"half")                   # an interrupted write
    meta = json.loads((dd / "d.json").read_text())
    meta["observation_shape"] = {"proprio": [5]}                 # metadata disagrees with the files
    (dd / "d.json").write_text(json.dumps(meta))
    errs = check_dataset(root)["errors"]
    assert len(errs) == 4, errs
    assert errs[0].startswith(f"{a / 'h0.h5'}: not a readable HDF5 file")
    assert errs[1].startswith(f"{b / 'b.json'}: not valid JSON")
    assert errs[2].startswith(f"{c / 'h9.h5.partial'}: a half-written file")
    assert errs[3] == f"{dd}: metadata says obs_dim 5, files hold 3"


def test_fast_mode_checks_layout_only(tmp_path):
    d = make_task(tmp_path / "ds", "a")
    with h5py.File(d / "h0.h5", "r+") as f:
        v = f["0-99"]["demonstrator_action"][()]
        v[0, 0] = np.nan
        f["0-99"]["demonstrator_action"][...] = v
    assert check_dataset(tmp_path / "ds", deep=True)["errors"]
    assert check_dataset(tmp_path / "ds", deep=False)["ok"]
    shutil.rmtree(d)
    d = make_task(tmp_path / "ds", "a")
    with h5py.File(d / "h0.h5", "r+") as f:
        f.move("0-99", "0-98")
    (err,) = check_dataset(tmp_path / "ds", deep=False)["errors"]
    assert str(d / "h0.h5") in err and "'0-98'" in err
