"""One build per output folder (lqrtree.lock): a second build into a running build's folder is a
one-line error that leaves the folder alone; a killed build's lock is free for its --resume."""
import json
import os
import signal
import subprocess
import sys

import pytest
from killing import PY, build_killing_one, wait_for

from lqrtree import load
from lqrtree.lock import LOCK, FolderBusy, FolderLock


def _run(args, env=None):
    return subprocess.run(PY + args, capture_output=True, text=True, timeout=300, env=env)


def test_a_lock_is_refused_while_held_and_free_once_released_or_its_holder_killed(tmp_path):
    lock = FolderLock(str(tmp_path))
    assert (tmp_path / LOCK).read_text() == f"{os.getpid()}\n"
    with pytest.raises(FolderBusy, match=rf"^{tmp_path} is in use by another build \(process {os.getpid()}\)"):
        FolderLock(str(tmp_path))
    lock.release()
    assert not (tmp_path / LOCK).exists()
    # a holder killed with the lock held: the file stays, naming it, and the lock is free
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from lqrtree.lock import FolderLock; "
                               "l = FolderLock(sys.argv[1]); print('held', flush=True); time.sleep(600)",
                               str(tmp_path)], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline() == "held\n"
    with pytest.raises(FolderBusy, match=rf"\(process {holder.pid}\)"):
        FolderLock(str(tmp_path))
    holder.send_signal(signal.SIGKILL)
    holder.wait(timeout=30)
    assert (tmp_path / LOCK).read_text() == f"{holder.pid}\n"
    lock = FolderLock(str(tmp_path))
    assert (tmp_path / LOCK).read_text() == f"{os.getpid()}\n"
    lock.release()


def test_a_second_build_into_a_running_builds_folder_fails_at_once_and_leaves_its_files(tmp_path):
    out = tmp_path / "out"
    # a long first build that writes its files only at its start (the goal) and at its end
    env = dict(os.environ, LQRTREE_CHECKPOINT_S="3600")
    # (its limit leaves the checks below time on a loaded machine; it is then ended by a Ctrl-C)
    first = subprocess.Popen(PY + ["build", "pendulum", "--seed", "5", "--max-iter", "100000",
                                   "--time-limit", "120", "--quiet", "--out", str(out)],
                             env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: (out / "checkpoint.json").exists() and (out / "report.json").exists(), first,
                  "its first checkpoint")
        assert (out / LOCK).read_text() == f"{first.pid}\n"
        before = {p.name: p.read_bytes() for p in out.iterdir()}
        for extra in ([], ["--resume"]):
            res = _run(["build", "pendulum", "--seed", "6", "--quiet", "--out", str(out)] + extra)
            lines = res.stderr.strip().splitlines()
            assert res.returncode == 2 and len(lines) == 1, res.stderr
            assert lines[0] == (f"error: {out} is in use by another build (process {first.pid}); wait "
                                f"for it to end, or stop it and build again with --resume")
            assert first.poll() is None                  # refused at once, not after the first
            assert {p.name: p.read_bytes() for p in out.iterdir()} == before
        first.send_signal(signal.SIGINT)
        _, err = first.communicate(timeout=300)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 130, err
    rep = json.loads((out / "report.json").read_text())
    assert rep["seed"] == 5 and rep["interrupted"] and rep["nodes"] == load(out).n_nodes > 1
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint.json", "report.json", "tree.npz"]


def test_a_killed_builds_folder_is_taken_over_by_its_resume(tmp_path):
    out = tmp_path / "out"
    args = ["build", "pendulum", "--seed", "5", "--max-iter", "40", "--workers", "2", "--quiet"]
    victim, _, rc, _ = build_killing_one(args, out, os.environ, lambda pid, _: [pid])   # the build itself
    assert rc == -signal.SIGKILL
    assert (out / LOCK).read_text() == f"{victim}\n"       # the dead build's lock file is left
    # right away: its workers, which may still finish their tasks, hold no lock
    res = _run(args + ["--out", str(out), "--resume"])
    assert res.returncode == 0, res.stderr
    assert json.loads((out / "report.json").read_text())["converged"]
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint.json", "report.json", "tree.npz"]
