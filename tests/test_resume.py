"""--resume: a build killed with SIGKILL and resumed grows the same tree as one never stopped."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from lqrtree import load

PY = [sys.executable, "-m", "lqrtree"]
#: a pendulum build of under ten seconds (8 nodes)
ARGS = ["build", "pendulum", "--seed", "5", "--max-iter", "40", "--quiet"]


def _run(args, env=None):
    return subprocess.run(PY + args, capture_output=True, text=True, timeout=300, env=env)


def _arrays(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files if k != "metadata"}


def _one_line_error(res, needle):
    lines = [ln for ln in res.stderr.strip().splitlines() if ln]
    assert res.returncode == 2 and len(lines) == 1, (res.returncode, res.stderr)
    assert lines[0].startswith("error: --resume: ") and needle in lines[0], lines[0]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("whole")
    res = _run(ARGS + ["--out", str(out)])
    assert res.returncode == 0, res.stderr
    return out


def test_killed_and_resumed_build_equals_the_uninterrupted_one(uninterrupted, tmp_path):
    out = tmp_path / "killed"
    env = dict(os.environ, LQRTREE_CHECKPOINT_S="0")        # a checkpoint after every batch
    proc = subprocess.Popen(PY + ARGS + ["--out", str(out)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ck = out / "checkpoint.json"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        # kill it once a checkpoint holds a branch beyond the goal
        if ck.exists() and json.loads(ck.read_text())["nodes"] >= 3:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the build ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    killed = json.loads(ck.read_text())
    whole_report = json.loads((uninterrupted / "report.json").read_text())
    assert 3 <= killed["nodes"] < whole_report["nodes"], "killed too late to test a resume"
    at_kill = load(out)                       # the files left by the kill are intact
    assert at_kill.n_nodes == killed["nodes"]

    res = _run(ARGS + ["--out", str(out), "--resume"])
    assert res.returncode == 0, res.stderr
    resumed, whole = load(out), load(uninterrupted)
    # no node lost: the tree at the kill is the first part of the resumed one
    assert resumed.n_nodes == whole.n_nodes > at_kill.n_nodes
    rows = at_kill.flat().offsets[-1]
    np.testing.assert_array_equal(resumed.flat().x0[:rows], at_kill.flat().x0)
    a, b = _arrays(out / "tree.npz"), _arrays(uninterrupted / "tree.npz")
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    rep = json.loads((out / "report.json").read_text())
    for k in ("samples", "nodes", "converged", "samples_inside", "samples_failed", "failure_reasons"):
        assert rep[k] == whole_report[k], k
    assert rep["wall_time_s"] > killed["state"]["report"]["wall_time_s"]
    # the usual permissions, and no temporary files left behind
    mode = 0o666 & ~_umask()
    for name in ("tree.npz", "report.json", "checkpoint.json"):
        assert (os.stat(out / name).st_mode & 0o777) == mode, name
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint.json", "report.json", "tree.npz"]


def _umask():
    m = os.umask(0)
    os.umask(m)
    return m


def test_a_build_cut_by_its_time_limit_resumes_to_the_same_tree(uninterrupted, tmp_path):
    out = tmp_path / "cut"
    whole = json.loads((uninterrupted / "report.json").read_text())
    # a third of the uninterrupted build's time (measured under the same load) cuts it mid-way
    res = _run(ARGS + ["--out", str(out), "--time-limit", f"{max(1.0, whole['wall_time_s'] / 3):.2f}"])
    assert res.returncode == 0, res.stderr
    cut = json.loads((out / "report.json").read_text())
    assert not cut["converged"] and cut["samples"] < whole["samples"]
    res = _run(ARGS + ["--out", str(out), "--resume"])          # no limit this time
    assert res.returncode == 0, res.stderr
    a, b = _arrays(out / "tree.npz"), _arrays(uninterrupted / "tree.npz")
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in b)
    assert json.loads((out / "report.json").read_text())["samples"] == whole["samples"]


def test_resume_of_a_finished_build_changes_nothing(uninterrupted, tmp_path):
    out = tmp_path / "again"
    out.mkdir()
    for name in ("tree.npz", "checkpoint.json", "report.json"):
        (out / name).write_bytes((uninterrupted / name).read_bytes())
    # what a kill in the middle of a write leaves behind goes with the resume
    for name in (".tree-x1y2.npz.tmp", "checkpoint.json.tmp", ".tree.pending.npz"):
        (out / name).write_bytes(b"cut short")
    res = _run(ARGS + ["--out", str(out), "--resume"])
    assert res.returncode == 0, res.stderr
    a, b = _arrays(out / "tree.npz"), _arrays(uninterrupted / "tree.npz")
    assert all(np.array_equal(a[k], b[k]) for k in b)
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint.json", "report.json", "tree.npz"]


def test_resume_with_other_options_or_nothing_to_resume_is_an_error(uninterrupted, tmp_path):
    base = ["build", "pendulum", "--max-iter", "40", "--quiet", "--out", str(uninterrupted), "--resume"]
    _one_line_error(_run(base + ["--seed", "3"]), "seed 5 (this command: 3)")
    _one_line_error(_run(base + ["--seed", "5", "--workers", "2"]), "workers 1 (this command: 2)")
    _one_line_error(_run(base + ["--seed", "5", "--verifier", "sos"]), "verifier")
    _one_line_error(_run(["build", "cart-pole", "--out", str(uninterrupted), "--resume", "--quiet"]),
                    "pendulum build")
    _one_line_error(_run(ARGS + ["--out", str(tmp_path / "empty"), "--resume"]), "no checkpoint")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "checkpoint.json").write_text("{not json")
    _one_line_error(_run(ARGS + ["--out", str(bad), "--resume"]), "not a readable checkpoint")
    # a tree that is not the checkpoint's
    other = tmp_path / "other"
    other.mkdir()
    (other / "checkpoint.json").write_bytes((uninterrupted / "checkpoint.json").read_bytes())
    (other / "tree.npz").write_bytes(b"PK\x03\x04garbage")
    _one_line_error(_run(ARGS + ["--out", str(other), "--resume"]), "is not the tree of")
