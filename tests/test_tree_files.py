"""Tree files: plain arrays plus JSON, atomic writes, clean failures on bad files."""
import json
import os
import zipfile

import numpy as np
import pytest

import lqrtree
from lqrtree.tree import TreeFileError, load


def test_round_trip_preserves_everything(small_pendulum_tree, tmp_path):
    tree, _, d = small_pendulum_tree
    path = tmp_path / "t.npz"
    tree.save(path)
    back = load(path)
    assert len(back.pieces) == len(tree.pieces)
    a, b = tree.flat(), back.flat()
    for k in ("t", "x0", "u0", "S", "K", "rho", "tgo"):
        np.testing.assert_array_equal(a[k], b[k])
    assert back.meta["build_report"] == tree.meta["build_report"]
    x = tree.pieces[-1].sol.x0[0]
    assert back.contains(x) == tree.contains(x)


def test_public_api(small_pendulum_tree):
    tree, _, d = small_pendulum_tree
    t = lqrtree.load(d)                       # a directory holding tree.npz
    ctrl = t.controller()
    ctrl.reset()
    u = ctrl(0.0, np.array([0.5, 0.0]))
    assert u.shape == (1,) and abs(u[0]) <= 3.0
    tk, xk, uk = t.goal_trajectory()
    np.testing.assert_allclose(xk[0], [np.pi, 0.0])
    assert t.contains(np.array([np.pi, 0.0]))


def test_file_is_plain_arrays_and_json(small_pendulum_tree):
    _, _, d = small_pendulum_tree
    with np.load(os.path.join(d, "tree.npz"), allow_pickle=False) as z:
        for k in z.files:
            assert z[k].dtype != object
        meta = json.loads(bytes(z["metadata"]).decode())
    assert meta["format"] == "lqrtree-tree" and meta["format_version"] == 1


def test_truncated_file_fails_cleanly(small_pendulum_tree, tmp_path):
    _, _, d = small_pendulum_tree
    raw = open(os.path.join(d, "tree.npz"), "rb").read()
    bad = tmp_path / "trunc.npz"
    bad.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(TreeFileError):
        load(bad)


def test_corrupted_file_fails_cleanly(small_pendulum_tree, tmp_path):
    _, _, d = small_pendulum_tree
    raw = bytearray(open(os.path.join(d, "tree.npz"), "rb").read())
    rng = np.random.default_rng(0)
    for i in rng.integers(100, len(raw) - 100, size=200):
        raw[i] ^= 0xFF
    bad = tmp_path / "corrupt.npz"
    bad.write_bytes(bytes(raw))
    with pytest.raises(TreeFileError):
        load(bad)


def test_foreign_files_fail_cleanly(tmp_path):
    other = tmp_path / "other.npz"
    np.savez(other, a=np.arange(3))
    with pytest.raises(TreeFileError, match="metadata"):
        load(other)
    text = tmp_path / "text.npz"
    text.write_text("hello")
    with pytest.raises(TreeFileError):
        load(text)
    pick = tmp_path / "pickle.npz"
    np.savez(pick, metadata=np.array([{"format": "lqrtree-tree"}], dtype=object))
    with pytest.raises(TreeFileError):
        load(pick)          # object arrays need pickle: refused, never executed
    with pytest.raises(TreeFileError, match="no tree file"):
        load(tmp_path / "missing.npz")


def test_wrong_version_is_named(small_pendulum_tree, tmp_path):
    _, _, d = small_pendulum_tree
    src = os.path.join(d, "tree.npz")
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(bytes(arrays["metadata"]).decode())
    meta["format_version"] = 99
    arrays["metadata"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    p = tmp_path / "v99.npz"
    np.savez(p, **arrays)
    with pytest.raises(TreeFileError, match="version 99"):
        load(p)


def test_save_is_atomic(small_pendulum_tree, tmp_path, monkeypatch):
    tree, _, _ = small_pendulum_tree
    path = tmp_path / "tree.npz"
    tree.save(path)
    before = path.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")
    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(OSError):
        tree.save(path)
    assert path.read_bytes() == before                       # the old file is intact
    assert [p.name for p in tmp_path.iterdir()] == ["tree.npz"]  # no temporary left behind
