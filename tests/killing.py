"""What the fault tests share: the processes below a process (read from /proc, Linux), a
command-line build with one of its processes killed in the middle, and the build it must equal."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np

PY = [sys.executable, "-m", "lqrtree"]
#: a pendulum build of a few seconds (10 nodes) with a window of extensions over two workers
ARGS = ["build", "pendulum", "--seed", "5", "--max-iter", "40", "--workers", "2", "--quiet"]


def build_whole(out):
    """The build of ARGS into ``out`` in which nothing died (exit 0); returns ``out``."""
    res = subprocess.run(PY + ARGS + ["--out", str(out)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    return out


def assert_same_tree_file(a, b):
    """The tree files ``a`` and ``b`` hold the same arrays (metadata aside), and b has branches."""
    a, b = (_tree_arrays(p) for p in (a, b))
    assert a.keys() == b.keys() and len(b["piece_table"]) > 1
    for k in b:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def _tree_arrays(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files if k != "metadata"}


def processes() -> dict:
    """pid -> (parent pid, state letter, command line) of every process."""
    out = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as fh:
                    f = fh.read().rsplit(")", 1)[1].split()
                with open(f"/proc/{d}/cmdline", "rb") as fh:
                    cmd = fh.read().replace(b"\0", b" ").decode(errors="replace").strip()
            except OSError:
                continue
            out[int(d)] = (int(f[1]), f[0], cmd)
    return out


def descendants(root: int, table: dict) -> list:
    """The processes below ``root`` in ``table`` (:func:`processes`), nearest first."""
    out, frontier = [], [root]
    while frontier:
        frontier = [p for p, (pp, _, _) in table.items() if pp in frontier and p not in out]
        out += frontier
    return out


def wait_for(cond, proc, what: str, timeout: float = 240):
    """Poll ``cond`` until it holds, while ``proc`` runs."""
    deadline = time.time() + timeout
    while not cond():
        assert proc.poll() is None, f"the build ended before {what}"
        assert time.time() < deadline, f"no {what} within {timeout} s"
        time.sleep(0.005)


def build_killing_one(args: list, out, env: dict, victims, min_nodes: int = 3):
    """``lqrtree`` ``args`` into ``out``, a checkpoint after every commit; once the checkpoint holds
    ``min_nodes`` nodes (past the workers' warm-up), SIGKILL the first process that
    ``victims(build_pid, processes())`` names.  Returns (the killed pid, the nodes at the kill,
    the build's exit status, its stderr)."""
    env = dict(env, LQRTREE_CHECKPOINT_S="0")
    proc = subprocess.Popen(PY + args + ["--out", str(out)], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    ck, found = out / "checkpoint.json", []

    def killed():
        if ck.exists() and json.loads(ck.read_text())["nodes"] >= min_nodes:
            pids = victims(proc.pid, processes())
            if pids:
                os.kill(pids[0], signal.SIGKILL)
                found.append((pids[0], json.loads(ck.read_text())["nodes"]))
        return bool(found)

    try:
        wait_for(killed, proc, "one of its processes could be killed")
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return (*found[0], proc.returncode, err)
