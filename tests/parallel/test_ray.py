"""--executor ray: a pendulum build on a Ray head started on loopback grows the same tree as the
local-process build of the same seed and workers, also when a Ray worker is killed mid-task (Ray
runs the task again); a task that kills every worker it runs on is a one-line error."""
import json
import os
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
import time

import pytest
from killing import ARGS, PY, assert_same_tree_file, build_killing_one, build_whole, descendants

pytest.importorskip("ray", reason="Ray is not installed (pip install 'lqrtree[cluster]')")



def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_env():
    """Ray (2.61 on) authenticates with a token shared by the cluster and its drivers: a fresh one."""
    return dict(os.environ, RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=secrets.token_hex(32))


@pytest.fixture(scope="module")
def ray_head(ray_env):
    """``ray start --head --block`` on loopback in a private temp dir, as (address, the head's
    process); ended by its own pid (the blocking head takes its cluster down with it), so no other
    Ray on the machine is touched."""
    ray_cli = os.path.join(os.path.dirname(sys.executable), "ray")
    if not os.path.exists(ray_cli):
        pytest.skip("no ray command beside this Python")
    port = _free_port()
    temp = tempfile.mkdtemp(prefix="lqr-ray-", dir="/tmp")   # short: Ray's socket paths have a limit
    head = subprocess.Popen([ray_cli, "start", "--head", "--block", "--node-ip-address=127.0.0.1",
                             f"--port={port}", "--num-cpus=2", "--include-dashboard=false",
                             "--disable-usage-stats", f"--temp-dir={temp}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ray_env)
    address = f"127.0.0.1:{port}"
    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            assert head.poll() is None, head.stderr.read()
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.5)
        else:
            pytest.fail("the Ray head did not come up within 120 s")
        yield address, head
    finally:
        head.terminate()
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            head.kill()
            head.wait(timeout=30)
        shutil.rmtree(temp, ignore_errors=True)


@pytest.fixture(scope="module")
def local(tmp_path_factory):
    """The local-process build of the same seed and workers."""
    return build_whole(tmp_path_factory.mktemp("local"))


def test_ray_build_equals_the_local_process_build(ray_head, ray_env, local, tmp_path):
    on_ray = tmp_path / "ray"
    res = subprocess.run(PY + ARGS + ["--out", str(on_ray), "--executor", "ray", "--address", ray_head[0]],
                         capture_output=True, text=True, timeout=300, env=ray_env)
    assert res.returncode == 0, res.stderr
    assert_same_tree_file(on_ray / "tree.npz", local / "tree.npz")


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="finds the Ray workers in /proc")
def test_a_ray_build_whose_worker_is_killed_mid_task_equals_the_local_process_build(ray_head, ray_env, local,
                                                                                     tmp_path):
    address, head = ray_head

    def running_an_extension(build_pid, table):
        # a worker of this head's raylet while it runs an extension (Ray titles it so)
        return [p for p in descendants(head.pid, table) if table[p][2].startswith("ray::run_extension")]

    out = tmp_path / "killed"
    victim, nodes_then, rc, err = build_killing_one(ARGS + ["--executor", "ray", "--address", address], out,
                                                    ray_env, running_an_extension)
    assert rc == 0, err
    rep = json.loads((out / "report.json").read_text())
    assert rep["converged"] and nodes_then < rep["nodes"]            # killed mid-build
    assert_same_tree_file(out / "tree.npz", local / "tree.npz")


#: a task that kills the Ray worker running it, each time, through the build's executor
_KILL_EVERY_RUN = """
import os, signal, sys
from lqrtree.parallel import make_executor
def die():
    os.kill(os.getpid(), signal.SIGKILL)
pool = make_executor(1, "ray", sys.argv[1])
try:
    h = pool.submit(die)
    pool.wait(h)
    pool.result(h)
except RuntimeError as exc:
    print(f"error: {exc}")
finally:
    pool.close()
"""


def test_a_ray_task_that_kills_every_worker_is_a_one_line_error_after_the_retries(ray_head, ray_env):
    from lqrtree.parallel import RETRIES
    res = subprocess.run([sys.executable, "-c", _KILL_EVERY_RUN, ray_head[0]], capture_output=True,
                         text=True, timeout=300, env=ray_env)
    assert res.returncode == 0, res.stderr
    # (Ray's own lines about each dead worker come too)
    assert [ln for ln in res.stdout.splitlines() if ln.startswith("error:")] == [
        f"error: a Ray worker process ended unexpectedly on each of the {RETRIES + 1} tries of one task"]


def test_unreachable_ray_address_is_a_one_line_error(tmp_path):
    res = subprocess.run(PY + ARGS + ["--out", str(tmp_path / "x"), "--executor", "ray",
                                      "--address", f"127.0.0.1:{_free_port()}"],
                         capture_output=True, text=True, timeout=300)
    lines = [ln for ln in res.stderr.strip().splitlines() if ln]
    assert res.returncode == 2 and lines[-1].startswith("error: ") and "Ray" in lines[-1], res.stderr
    assert "Traceback" not in res.stderr
