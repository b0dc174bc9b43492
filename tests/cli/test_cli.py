"""The command line: exact interfaces, one-line errors with exit status 2, Ctrl-C keeps the work."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from lqrtree import load
from lqrtree.cli import main
from lqrtree.planner import build_options

PY = [sys.executable, "-m", "lqrtree"]


def run(args, timeout=600, **kw):
    return subprocess.run(PY + args, capture_output=True, text=True, timeout=timeout, **kw)


def _one_line_error(res, needle):
    assert res.returncode == 2, (res.returncode, res.stderr)
    lines = [ln for ln in res.stderr.strip().splitlines() if ln]
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("error: ") and needle in lines[0], lines[0]
    assert "Traceback" not in res.stderr


@pytest.mark.parametrize("args,needle", [
    (["build", "quadrotor", "--out", "x"], "quadrotor"),
    (["build", "pendulum"], "--out"),
    (["build", "pendulum", "--out", "x", "--seed", "abc"], "--seed"),
    (["build", "pendulum", "--out", "x", "--max-iter", "0"], "--max-iter"),
    (["build", "pendulum", "--out", "x", "--verifier", "magic"], "magic"),
    (["build", "pendulum", "--out", "x", "--workers", "-1"], "--workers"),
    (["evaluate", "nowhere", "--samples", "10", "--seed", "0"], "no tree file"),
    (["frobnicate"], "frobnicate"),
])
def test_user_errors_exit_2_with_one_line(args, needle, tmp_path):
    _one_line_error(run(args, cwd=tmp_path), needle)


def test_build_out_is_a_file(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    _one_line_error(run(["build", "pendulum", "--out", str(f), "--quiet"]), "not a directory")


@pytest.mark.parametrize("x0,needle", [
    ("1,2,3", "needs 2 values"),
    ("1", "needs 2 values"),
    ("1,abc", "comma-separated"),
    ("nan,0", "finite"),
    ("inf,0", "finite"),
    ("", "comma-separated"),
])
def test_simulate_bad_vectors(small_pendulum_tree, x0, needle):
    _, _, d = small_pendulum_tree
    _one_line_error(run(["simulate", d, "--x0", x0]), needle)


def test_evaluate_bad_options(small_pendulum_tree, tmp_path):
    _, _, d = small_pendulum_tree
    _one_line_error(run(["evaluate", d, "--samples", "0", "--seed", "1"]), "--samples")
    _one_line_error(run(["evaluate", d, "--samples", "5", "--seed", "1", "--noise", "nan"]), "--noise")
    _one_line_error(run(["evaluate", d, "--samples", "5", "--seed", "1", "--noise", "-1"]), "--noise")
    _one_line_error(run(["evaluate", d, "--samples", "5"]), "--seed")
    bad = tmp_path / "tree.npz"
    bad.write_bytes(b"PK\x03\x04garbage")
    _one_line_error(run(["evaluate", str(tmp_path), "--samples", "5", "--seed", "1"]), "not a readable tree file")
    _one_line_error(run(["plot", d, "--out", str(tmp_path / "no_such_dir" / "x.png")]), "does not exist")
    _one_line_error(run(["plot", d, "--out", str(tmp_path / "x.jpg")]), ".png")


def test_help_for_every_command():
    for cmd in ([], ["build"], ["evaluate"], ["simulate"], ["plot"]):
        res = run(cmd + ["--help"])
        assert res.returncode == 0 and "usage:" in res.stdout


def test_evaluate_json_has_the_spec_keys(small_pendulum_tree):
    _, _, d = small_pendulum_tree
    res = run(["evaluate", d, "--samples", "40", "--seed", "2", "--json", "--quiet"])
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    for k in ("samples", "success_fraction", "in_funnel_fraction", "in_funnel_success_fraction",
              "root_only_success_fraction", "goal_funnel_fraction", "wall_time_s"):
        assert k in out
    assert out["samples"] == 40
    # the goal's region of attraction is one of the tree's funnels, and its states all succeed
    assert 0 < out["goal_funnel_fraction"] <= out["in_funnel_fraction"]
    assert out["goal_funnel_fraction"] <= out["root_only_success_fraction"]
    again = json.loads(run(["evaluate", d, "--samples", "40", "--seed", "2", "--json", "--quiet"]).stdout)
    assert again["success_fraction"] == out["success_fraction"]        # seeded


def test_evaluate_inside_draws_every_state_in_a_funnel(small_pendulum_tree, monkeypatch):
    tree, _, d = small_pendulum_tree
    res = run(["evaluate", d, "--samples", "30", "--seed", "1", "--inside", "--json", "--quiet"])
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["draw"] == "funnels" and out["in_funnel_samples"] == 30
    # the report's in-funnel figures hold by construction; what the draw promises is checked on
    # the states it ran: each inside some funnel slice (V <= rho, row by row, not tree.contains),
    # most of them in branches (not the goal's region alone), and they reach the goal
    from lqrtree import evaluation
    seen = []
    real = evaluation.rollouts

    def spy(tree, X0, **kw):
        if not kw.get("root_only"):
            seen.append(np.array(X0))
        return real(tree, X0, **kw)
    monkeypatch.setattr(evaluation, "rollouts", spy)
    rep = evaluation.evaluate(tree, 40, seed=1, inside=True)
    X = np.concatenate(seen)
    fl = tree.flat()
    dx = tree.system.wrap(X[:, None, :] - fl.x0[None])
    V = np.einsum("bki,kij,bkj->bk", dx, fl.form, dx)
    held = V <= fl.rho[None]
    assert len(X) == 40 and held.any(axis=1).all()
    goal_rows = fl.piece == 0
    assert (~held[:, goal_rows].any(axis=1)).mean() >= 0.5
    assert rep["success_fraction"] >= 0.97


def test_simulate_and_plot_write_pictures(small_pendulum_tree, tmp_path):
    _, _, d = small_pendulum_tree
    png, gif = tmp_path / "sim.png", tmp_path / "sim.gif"
    res = run(["simulate", d, "--x0", "0.2,0", "--noise", "0.05", "--duration", "4", "--plot", str(png),
               "--animate", str(gif), "--json"])
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["x0"] == [0.2, 0.0]
    assert png.read_bytes()[:4] == b"\x89PNG" and gif.read_bytes()[:3] == b"GIF"
    tree_png = tmp_path / "tree.png"
    assert run(["plot", d, "--out", str(tree_png)]).returncode == 0
    assert tree_png.read_bytes()[:4] == b"\x89PNG"


def test_build_writes_tree_and_report(tmp_path):
    out = tmp_path / "b"
    assert main(["build", "pendulum", "--out", str(out), "--max-iter", "5", "--seed", "4", "--quiet"]) == 0
    rep = json.loads((out / "report.json").read_text())
    for k in ("system", "verifier", "seed", "samples", "nodes", "converged", "wall_time_s",
              "time_breakdown_s", "version"):
        assert k in rep
    assert set(rep["time_breakdown_s"]) >= {"trajopt", "tvlqr", "verify", "other"}
    assert rep["system"] == "pendulum" and rep["seed"] == 4 and rep["converged"]
    assert load(out).n_nodes == rep["nodes"]
    # convergence is MAXITER covered-or-failed samples in a row; each branch's sample is recorded
    assert rep["longest_streak"] == 5
    added = rep["nodes_added_at"]
    assert len(added) == rep["nodes"] - 1 and added == sorted(added) and all(1 <= a <= rep["samples"] - 5 for a in added)


def test_ctrl_c_saves_a_loadable_partial_tree(tmp_path):
    out = tmp_path / "partial"
    proc = subprocess.Popen(PY + ["build", "pendulum", "--out", str(out), "--max-iter", "100000", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # wait until the build has started (the goal is checkpointed first), let it grow, interrupt it
    deadline = time.time() + 120
    while time.time() < deadline and not (out / "tree.npz").exists():
        time.sleep(0.2)
    time.sleep(8)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    tree = load(out)
    rep = json.loads((out / "report.json").read_text())
    assert rep["interrupted"] and not rep["converged"]
    # the saved tree is the work done until Ctrl-C (branches, not the goal alone saved at the
    # start), the one the report describes, and its funnels still hold their branches' starts
    assert tree.n_nodes == rep["nodes"] >= 2
    assert tree.meta["build_report"]["samples"] == rep["samples"] > rep["nodes"]
    starts = [p.sol.x0[0] for p in tree.pieces if p.node > 0]
    assert starts and all(tree.contains(x) for x in starts)


def test_limit_cycle_bad_options(tmp_path):
    _one_line_error(run(["limit-cycle", "--out", str(tmp_path), "--step-length", "5"]), "--step-length")
    _one_line_error(run(["limit-cycle", "--out", str(tmp_path), "--speed", "-1"]), "--speed")
    _one_line_error(run(["limit-cycle", "--out", str(tmp_path), "--jump", "magic"]), "magic")


def _tree_arrays(path):
    with np.load(os.path.join(path, "tree.npz"), allow_pickle=False) as z:
        return {k: z[k] for k in z.files if k != "metadata"}


def test_build_with_two_workers_is_reproducible(tmp_path):
    trees = []
    for k, seed in enumerate((2, 2, 3)):
        out = tmp_path / f"w{k}"
        res = run(["build", "pendulum", "--out", str(out), "--max-iter", "6", "--seed", str(seed),
                   "--workers", "2", "--quiet"])
        assert res.returncode == 0, res.stderr
        trees.append(_tree_arrays(out))
    a, b, c = trees
    assert len(a["piece_table"]) >= 2 and set(a) == set(b)         # more than the goal
    for k in a:                                                       # every array of the file
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert a["x0"].shape != c["x0"].shape or not np.array_equal(a["x0"], c["x0"])   # the seed matters


def test_checkpoints_load_and_match_their_reports(tmp_path):
    # every checkpoint the build hands out is a loadable tree file whose nodes and report agree
    from lqrtree.planner import build
    from lqrtree.systems import Pendulum
    seen = []

    def checkpoint(tree, rep, state=None):
        path = tmp_path / f"ck{len(seen)}.npz"
        tree.save(path)
        seen.append((path, json.loads(json.dumps(rep.to_json()))))

    sys_ = Pendulum()
    tree, rep = build(sys_, build_options(sys_, max_iter=6, seed=5), checkpoint=checkpoint,
                      checkpoint_every_s=0.0)
    assert len(seen) >= 3
    nodes = []
    for path, r in seen:
        back = load(path)
        assert back.n_nodes == r["nodes"] and back.meta["build_report"] == r
        nodes.append(r["nodes"])
    assert nodes[0] == 1 and nodes == sorted(nodes) and nodes[-1] == rep.nodes == tree.n_nodes >= 2
    last = load(seen[-1][0]).flat()
    for k in ("x0", "form", "cost", "K", "rho", "tgo"):
        np.testing.assert_array_equal(getattr(last, k), getattr(tree.flat(), k))


@pytest.fixture(scope="module")
def pendulum_kernels_compiled():
    """A short build in this process first: the pendulum's generated kernels (lqrtree.kernels.generate)
    are then in numba's cache on disk, so that the workers of an 8 s build do not spend it compiling
    them on a machine that has not yet (CI's first run)."""
    from lqrtree.planner import build
    from lqrtree.systems import get_system
    pend = get_system("pendulum")
    build(pend, build_options(pend, max_iter=5, seed=0))


@pytest.mark.parametrize("workers", [1, 2])
def test_time_limit_ends_a_build(tmp_path, workers, pendulum_kernels_compiled):
    out = tmp_path / "tl"
    t0 = time.perf_counter()
    res = run(["build", "pendulum", "--out", str(out), "--max-iter", "100000", "--time-limit", "8",
               "--workers", str(workers), "--quiet"], timeout=180)   # without the limit: hours
    wall = time.perf_counter() - t0
    assert res.returncode == 0, res.stderr
    rep = json.loads((out / "report.json").read_text())
    assert not rep["converged"] and not rep.get("interrupted")
    # stopped by the limit, not by convergence or the sample cap: after it, and within the
    # extensions in flight (a worker's collocation is not cut short; 2 cores shared by the suite)
    # (a batch the limit cuts short is rolled back for --resume: 8 s leaves room for one to finish)
    assert 8.0 <= rep["wall_time_s"] <= 60.0 and wall < 120.0
    assert 1 <= rep["samples"] < 100000 and load(out).n_nodes == rep["nodes"]


def test_sos_tree_keeps_its_promise_under_the_real_policy(tmp_path):
    # --verifier sos end to end: a built tree, its policy from states drawn in its funnels (most
    # in branches, where the goal's controller alone fails)
    out = tmp_path / "sos"
    res = run(["build", "pendulum", "--out", str(out), "--verifier", "sos", "--max-iter", "5", "--seed", "2",
               "--quiet"])
    assert res.returncode == 0, res.stderr
    rep = json.loads((out / "report.json").read_text())
    assert rep["verifier"] == "sos" and rep["nodes"] >= 2
    res = run(["evaluate", str(out), "--samples", "100", "--seed", "3", "--inside", "--json", "--quiet"])
    assert res.returncode == 0, res.stderr
    ev = json.loads(res.stdout)
    assert ev["success_fraction"] >= 0.99 and ev["root_only_success_fraction"] < 0.9
