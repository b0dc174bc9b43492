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
from lqrtree.checkpoint import PENDING, _sha256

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


def _whole(tmp_path_factory, args):
    out = tmp_path_factory.mktemp("whole")
    res = _run(args + ["--out", str(out)])
    assert res.returncode == 0, res.stderr
    return out


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    return _whole(tmp_path_factory, ARGS)


@pytest.fixture(scope="module")
def uninterrupted_two(tmp_path_factory):
    """Two workers: a window of extensions in flight at every checkpoint (lqrtree.planner.build)."""
    return _whole(tmp_path_factory, ARGS + ["--workers", "2"])


@pytest.mark.parametrize("workers", [1, 2])
def test_killed_and_resumed_build_equals_the_uninterrupted_one(workers, request, tmp_path):
    uninterrupted = request.getfixturevalue("uninterrupted" if workers == 1 else "uninterrupted_two")
    args = ARGS + ["--workers", str(workers)]
    out = tmp_path / "killed"
    env = dict(os.environ, LQRTREE_CHECKPOINT_S="0")        # a checkpoint after every commit
    proc = subprocess.Popen(PY + args + ["--out", str(out)], env=env,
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
    # the files left by the kill are intact: the checkpoint's tree is tree.npz, or the pending tree
    # when the kill came between writing the checkpoint and renaming that tree into place
    pending = out / PENDING
    named = pending if pending.exists() and _sha256(str(pending)) == killed["tree_sha256"] else out / "tree.npz"
    at_kill = load(named)
    assert _sha256(str(named)) == killed["tree_sha256"] and at_kill.n_nodes == killed["nodes"]

    res = _run(args + ["--out", str(out), "--resume"])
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
    whole = json.loads((uninterrupted / "report.json").read_text())
    # a third of the uninterrupted build's time cuts it mid-way, unless the machine's load was
    # heavier then than now: then a sixth, a twelfth (the build takes a few seconds)
    for k, share in enumerate((3, 6, 12)):
        out = tmp_path / f"cut{k}"
        res = _run(ARGS + ["--out", str(out), "--time-limit", f"{max(1.0, whole['wall_time_s'] / share):.2f}"])
        assert res.returncode == 0, res.stderr
        cut = json.loads((out / "report.json").read_text())
        if not cut["converged"]:
            break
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


def _tree_arrays(tree, path):
    tree.save(path)
    return _arrays(path)


def _resumed_from_commits(sys_, opts, pick, tmp_path):
    """Build with a checkpoint after every commit, then resume from the states ``pick`` chooses
    ((index, states) -> indices); each resumed build must grow the uninterrupted tree."""
    from lqrtree.planner import BuildState, build
    states = []

    def checkpoint(tree, rep, state):
        # as written to and read from checkpoint.json
        states.append((tree.copy(), BuildState.from_json(json.loads(json.dumps(state.to_json()))),
                       rep.samples_falsified))

    whole, rep = build(sys_, opts, checkpoint=checkpoint, checkpoint_every_s=0.0)
    want = _tree_arrays(whole, tmp_path / "whole.npz")
    chosen = pick(states)
    assert chosen and all(states[i][1].replay for i in chosen), "no checkpoint with draws in flight"
    for i in chosen:
        tree, state, _ = states[i]
        again, rep2 = build(sys_, opts, resume=(tree, state))
        got = _tree_arrays(again, tmp_path / f"resumed{i}.npz")
        assert got.keys() == want.keys()
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=f"state {i}: {k}")
        for k in ("samples", "nodes", "converged", "samples_inside", "samples_failed",
                  "samples_falsified", "failure_reasons"):
            assert getattr(rep2, k) == getattr(rep, k), (i, k)
    return states, rep


def test_a_windowed_build_resumed_with_draws_in_flight_grows_the_same_tree(tmp_path):
    # two workers: every checkpoint but the last has extensions in flight, which the resume draws
    # again against the tree's first pieces as they were when they were first drawn
    from lqrtree.planner import build_options
    from lqrtree.systems import Pendulum
    sys_ = Pendulum()
    opts = build_options(sys_, seed=5, max_iter=40, workers=2)
    _resumed_from_commits(sys_, opts, lambda st: [i for i in (1, len(st) // 3, 2 * len(st) // 3)
                                                  if st[i][1].replay], tmp_path)


def test_a_falsifying_build_resumed_with_an_exclusion_in_flight_grows_the_same_tree(tmp_path):
    # tree falsification: a sample drawn (and excluded from the funnels that held it) but not
    # committed when the checkpoint is taken; the checkpoint's tree holds no such exclusion and
    # the resume makes it again
    from lqrtree.planner import build_options
    from lqrtree.systems import get_system
    sys_ = get_system("cart-pole")
    opts = build_options(sys_, seed=5, max_iter=60, falsify_block=16, workers=2)

    def in_flight(states):
        # the states just before the falsified sample's commit: it is in flight in both
        first = next(i for i, (_, _, f) in enumerate(states) if f > 0)
        return [i for i in (first - 2, first - 1) if i > 0]

    _, rep = _resumed_from_commits(sys_, opts, in_flight, tmp_path)
    assert rep.samples_falsified >= 1
