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

PY = [sys.executable, "-m", "lqrtree"]


def run(args, **kw):
    return subprocess.run(PY + args, capture_output=True, text=True, timeout=600, **kw)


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
              "root_only_success_fraction", "wall_time_s"):
        assert k in out
    assert out["samples"] == 40
    again = json.loads(run(["evaluate", d, "--samples", "40", "--seed", "2", "--json", "--quiet"]).stdout)
    assert again["success_fraction"] == out["success_fraction"]        # seeded


def test_evaluate_inside_draws_every_state_in_a_funnel(small_pendulum_tree):
    _, _, d = small_pendulum_tree
    res = run(["evaluate", d, "--samples", "30", "--seed", "1", "--inside", "--json", "--quiet"])
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["draw"] == "funnels" and out["in_funnel_fraction"] == 1.0 and out["in_funnel_samples"] == 30
    assert out["in_funnel_success_fraction"] == out["success_fraction"]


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


def test_ctrl_c_saves_a_loadable_partial_tree(tmp_path):
    out = tmp_path / "partial"
    proc = subprocess.Popen(PY + ["build", "pendulum", "--out", str(out), "--max-iter", "100000", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # wait until the build has grown past the goal, then interrupt it
    deadline = time.time() + 120
    while time.time() < deadline and not (out / "tree.npz").exists():
        time.sleep(0.2)
    time.sleep(5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    tree = load(out)
    rep = json.loads((out / "report.json").read_text())
    assert rep["interrupted"] and not rep["converged"]
    assert tree.n_nodes == rep["nodes"] >= 1


def test_limit_cycle_bad_options(tmp_path):
    _one_line_error(run(["limit-cycle", "--out", str(tmp_path), "--step-length", "5"]), "--step-length")
    _one_line_error(run(["limit-cycle", "--out", str(tmp_path), "--speed", "-1"]), "--speed")
    _one_line_error(run(["limit-cycle", "--out", str(tmp_path), "--jump", "magic"]), "magic")


def test_build_with_two_workers_is_reproducible(tmp_path):
    trees = []
    for k in range(2):
        out = tmp_path / f"w{k}"
        res = run(["build", "pendulum", "--out", str(out), "--max-iter", "6", "--seed", "2", "--workers", "2", "--quiet"])
        assert res.returncode == 0, res.stderr
        trees.append(load(out).flat())
    assert len(trees[0]["rho"]) == len(trees[1]["rho"])
    np.testing.assert_array_equal(trees[0]["x0"], trees[1]["x0"])
