"""Tree files: plain arrays plus JSON, atomic writes, clean failures on bad files."""
import io
import json
import os
import zipfile

import numpy as np
import pytest

import lqrtree
from lqrtree.tree import TreeFileError, load
from lqrtree.planner import build_options


def test_round_trip_preserves_everything(small_pendulum_tree, tmp_path):
    tree, _, d = small_pendulum_tree
    path = tmp_path / "t.npz"
    tree.save(path)
    back = load(path)
    assert len(back.pieces) == len(tree.pieces)
    a, b = tree.flat(), back.flat()
    for k in ("t", "x0", "u0", "form", "cost", "cost_dot", "K", "rho", "tgo"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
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


def test_save_gives_the_umask_permissions(small_pendulum_tree, tmp_path):
    # the Python API's files as the CLI's: readable by a group sharing a results folder
    tree, _, _ = small_pendulum_tree
    old = os.umask(0o022)
    try:
        tree.save(tmp_path / "a.npz")
        os.umask(0o027)
        tree.save(tmp_path / "b.npz")
    finally:
        os.umask(old)
    assert os.stat(tmp_path / "a.npz").st_mode & 0o777 == 0o644
    assert os.stat(tmp_path / "b.npz").st_mode & 0o777 == 0o640


# ---- the tree remembers its system ------------------------------------------------------------
def _custom_trees():
    """A tree of a non-default model of each kind: a short pendulum build, the cart-pole's goal,
    and a walker's cycle on a slope with a heavier hip (its periodic TVLQR, a nominal funnel)."""
    from lqrtree.goal import CycleGoal
    from lqrtree.tree import Tree
    from lqrtree.goal.gait import find_limit_cycle
    from lqrtree.goal.riccati import periodic_tvlqr
    from lqrtree.planner import build, goal_tree
    from lqrtree.systems.base import Box
    from lqrtree.systems.cart_pole import CartPole
    from lqrtree.systems.compass_gait import CompassGait
    pend = lqrtree.get_system("pendulum", mass=1.3, damping=0.05, torque_limit=2.5, Q=np.diag([5.0, 2.0]),
                              R=[[9.0]], eval_region=Box(np.array([-2.0, -3.0]), np.array([2.0, 3.0])))
    yield build(pend, build_options(pend, max_iter=5, seed=1))[0]
    cp = CartPole(mass_cart=8.0, mass_pole=1.5, length=0.6, force_limit=60.0, Q=np.diag([1.0, 9.0, 0.2, 1.0]),
                  R=np.array([[0.01]]), sample_region=Box(np.array([-0.5, -3.0, -1.0, -2.0]),
                                                          np.array([0.5, 3.0, 1.0, 2.0])))
    yield goal_tree(cp, build_options(cp, verifier="sampling"), np.random.default_rng(0))
    cg = CompassGait(mass_hip=11.0, mass_leg=4.5, slope=0.01, torque_limit=15.0, Q=np.diag([8.0, 9.0, 1.0, 2.0]))
    sol, info = periodic_tvlqr(cg, find_limit_cycle(cg))
    assert info["converged"]
    yield Tree(cg, goal=CycleGoal(sol, np.full(len(sol.t), 0.01), None))


def test_a_non_default_system_survives_the_file(tmp_path):
    rng = np.random.default_rng(7)
    for k, tree in enumerate(_custom_trees()):
        sys_ = tree.system
        tree.save(tmp_path / f"{k}.npz")
        back = load(tmp_path / f"{k}.npz")
        new = back.system
        assert type(new) is type(sys_) and new.params() == sys_.params()
        X = sys_.sample_states(sys_.sample_region, rng, 50)
        U = rng.uniform(sys_.u_min, sys_.u_max, (50, sys_.m))
        np.testing.assert_array_equal(new.f(X, U), sys_.f(X, U))
        for a in ("u_min", "u_max", "Q", "R"):
            np.testing.assert_array_equal(getattr(new, a), getattr(sys_, a))
        for a in ("sample_region", "eval_region"):
            r, s = getattr(new, a), getattr(sys_, a)
            assert type(r) is type(s) and r.contains(X).tolist() == s.contains(X).tolist()
            np.testing.assert_array_equal(r.low, s.low)
            np.testing.assert_array_equal(r.high, s.high)
        before, after = tree.controller(), back.controller()
        for x in X:
            before.reset()
            after.reset()
            np.testing.assert_array_equal(after(0.0, x), before(0.0, x))
        # the check can fail: the registry's defaults are a different model at these states
        default = lqrtree.get_system(sys_.name)
        assert np.abs(default.f(X, U) - sys_.f(X, U)).max() > 1e-3
        assert not np.array_equal(default.Q, sys_.Q)


def _arrays_and_meta(src):
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, json.loads(bytes(arrays["metadata"]).decode())


def _write(path, arrays, meta):
    arrays = dict(arrays, metadata=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8))
    np.savez(path, **arrays)
    return path


def test_a_file_without_system_parameters_loads_the_defaults(small_pendulum_tree, tmp_path):
    _, _, d = small_pendulum_tree
    arrays, meta = _arrays_and_meta(os.path.join(d, "tree.npz"))
    del meta["system_params"]
    tree = load(_write(tmp_path / "old.npz", arrays, meta))
    assert tree.system.params() == lqrtree.get_system("pendulum").params()


def _bad_links(table):
    t = table.copy()
    t[-1, 1] = len(t)                   # next_piece beyond the table
    yield t, "next_piece"
    t = table.copy()
    t[-1, 1] = -1
    yield t, "next_piece"
    t = table.copy()
    t[-1, 2] = 10 ** 6                  # next_index beyond its next piece's grid
    yield t, "next_index"
    t = table.copy()
    t[-1, 1] = len(t) - 1               # a branch handing over to itself: a loop
    yield t, "hand over"
    t = table.copy()
    t[:, 0] += 1                        # no goal node
    yield t, "nodes"
    t = table.copy()
    t[-1, 3] = 7
    yield t, "flags"


def test_bad_contents_of_a_valid_zip_are_tree_file_errors(small_pendulum_tree, tmp_path):
    _, _, d = small_pendulum_tree
    arrays, meta = _arrays_and_meta(os.path.join(d, "tree.npz"))
    G = len(arrays["rho"])
    cases = [({"x0": arrays["x0"][:, :1]}, {}, "'x0'"),                    # wrong shape
             ({"S": arrays["S"][:-1]}, {}, "'S'"),
             ({"K": arrays["K"].astype(np.float32).astype(str)}, {}, "'K'"),  # strings, not numbers
             ({"rho": np.where(np.arange(G) == G // 2, np.nan, arrays["rho"])}, {}, "'rho'"),
             ({"offsets": arrays["offsets"][::-1]}, {}, "offsets"),
             ({}, {"system": "quadrotor"}, "unknown system 'quadrotor'"),
             ({}, {"system": ["pendulum"]}, "'system' must be a string"),
             ({}, {"system_params": {"mass": -1.0}}, "mass must be a positive number"),
             ({}, {"system_params": {"mass": "heavy"}}, "mass must be a number"),
             ({}, {"system_params": {"wheels": 4}}, "unknown pendulum parameter"),
             ({}, {"system_params": [1.0]}, "mapping")]
    cases += [({"piece_table": t}, {}, needle) for t, needle in _bad_links(arrays["piece_table"])]
    for k, (arr, met, needle) in enumerate(cases):
        p = _write(tmp_path / f"bad{k}.npz", dict(arrays, **arr), dict(meta, **met))
        with pytest.raises(TreeFileError, match=needle):
            load(p)
    # the unchanged arrays load: the failures above are the edits'
    assert load(_write(tmp_path / "good.npz", arrays, meta)).n_nodes > 1


class _WritesAFile:
    """Unpickling this writes a file (a stand-in for any code a pickle can run)."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        import pathlib
        return pathlib.Path.write_text, (pathlib.Path(self.path), "pickle code ran")


def test_a_pickled_payload_is_never_run(small_pendulum_tree, tmp_path):
    import pickle
    _, _, d = small_pendulum_tree
    marker = tmp_path / "side_effect"
    pickle.loads(pickle.dumps(_WritesAFile(marker)))       # the payload is live ...
    assert marker.exists()
    marker.unlink()
    arrays, meta = _arrays_and_meta(os.path.join(d, "tree.npz"))
    evil = np.empty(1, dtype=object)
    evil[0] = _WritesAFile(marker)
    for key in ("extra", "rho"):                            # an extra entry, or in place of one
        p = tmp_path / f"evil_{key}.npz"
        np.savez(p, **dict(arrays, **{key: evil}))
        with pytest.raises(TreeFileError, match="Python objects"):
            load(p)
        assert not marker.exists()                          # ... and loading never ran it


def _row_edits(arrays):
    """(edit, the words of its error) of a pendulum tree's arrays: each a file the policy could
    not run (a NaN input, a LinAlgError, a division by zero) that loading must refuse."""
    G = len(arrays["rho"])
    offs, table = arrays["offsets"], arrays["piece_table"]
    r = int(offs[1]) + 3                                  # a row of the first branch
    S = arrays["S"]

    def at(key, row, value):
        a = arrays[key].copy()
        a[row] = value
        return {key: a}
    lo, hi = int(offs[1]), int(offs[2])
    t_uneven = arrays["t"].copy()
    t_uneven[lo:hi] *= 1 + 0.1 * np.linspace(0, 1, hi - lo)
    t_flat = arrays["t"].copy()
    t_flat[lo:hi] = 0.0
    yield at("S", r, S[r] + np.triu(np.ones_like(S[r]), 1)), "'S' is not symmetric"
    yield at("S", r, -S[r]), r"'S' is not positive definite \(row %d\)" % r
    yield {**at("S", r, np.zeros_like(S[r])), **at("rho", r, 0.0)}, r"'S' is singular \(row %d\)" % r
    yield at("S", r, S[r] * 1e-60), "not positive definite"
    yield at("rho", r, -1.0), "negative funnel level"
    yield at("rho", 0, 0.0), "the goal's piece must have a funnel"
    yield at("x0", r, 1e60), "beyond 1e\\+50"
    yield at("K", r, np.inf), "'K' holds a value that is NaN, infinite"
    yield {"t": t_uneven}, "piece 1: its grid's times must increase in equal steps"
    yield {"t": t_flat}, "piece 1: its grid's times must increase"
    yield {"t": arrays["t"] * 1e-12}, "in equal steps of 1e-09 s or more"  # t / step overflows an integer
    yield {"t": arrays["t"] + 2e4}, "times beyond 10000 s"
    yield {"t": arrays["t"] * 4600}, "would take .* s to reach the goal"
    yield {"u0": arrays["u0"].astype(np.int64)}, r"'u0' is malformed \(dtype int64"
    yield {"K": arrays["K"].astype(complex)}, r"'K' is malformed \(dtype complex128"
    yield {"offsets": np.array([0, 1, G])}, "pieces of at least two rows"
    for col, value, needle in ((3, 1, "impact flags on a system without impacts"),
                               (4, 0, "stationary for a fixed point"), (1, 1, "hand over to itself")):
        t = table.copy()
        t[0 if col != 3 else -1, col] = value
        yield {"piece_table": t}, needle
    t = table.copy()
    t[1, 0] = 0
    yield {"piece_table": t}, "the first piece alone"


def _meta_edits(meta):
    yield dict(meta, format_version=True), "format version True"
    yield dict(meta, format_version=1.0), "format version 1.0"
    yield dict(meta, goal=[]), "'goal' must be a mapping, got list"
    yield dict(meta, build_report="done"), "'build_report' must be a mapping"
    yield dict(meta, goal_core_level="x"), "'goal_core_level' must be a finite positive number"
    yield dict(meta, goal={"period_s": -1.0}), "period_s must be a finite positive number"
    yield dict(meta, goal={"basin": {"periods": 2.5}}), "basin periods must be a whole number"
    yield dict(meta, build_options=3), "'build_options' must be a mapping"
    yield dict(meta, system_params={"Q": [[1, 2], [3]]}), "entry 'Q' must be a number, an array"
    yield {k: v for k, v in meta.items() if k != "system"}, "names no system"


def test_what_the_policy_leans_on_is_checked(small_pendulum_tree, tmp_path):
    _, _, d = small_pendulum_tree
    arrays, meta = _arrays_and_meta(os.path.join(d, "tree.npz"))
    cases = [(dict(arrays, **edit), meta, needle) for edit, needle in _row_edits(arrays)]
    cases += [(arrays, m, needle) for m, needle in _meta_edits(meta)]
    for k, (arr, met, needle) in enumerate(cases):
        p = _write(tmp_path / f"bad{k}.npz", arr, met)
        with pytest.raises(TreeFileError, match=needle) as err:
            load(p)
        assert str(p) in str(err.value) and "\n" not in str(err.value)
    # widened or narrowed floats are fine: the arrays are read as float64
    back = load(_write(tmp_path / "f32.npz", dict(arrays, K=arrays["K"].astype(np.float32),
                                                   S=arrays["S"].astype(np.longdouble)), meta))
    assert back.flat().K.dtype == np.float64 and back.contains(np.array([np.pi, 0.0]))


def test_foreign_files_get_our_words(tmp_path):
    """numpy's message for a file it cannot read advises loading it "unsafely using the
    allow_pickle= keyword": never to be shown for a tree file from elsewhere."""
    bad = {"text.npz": b"hello\n", "random.npz": np.random.default_rng(0).bytes(2000), "empty.npz": b""}
    buf = io.BytesIO()
    np.save(buf, np.arange(3.0))
    bad["plain.npz"] = buf.getvalue()                     # an .npy, not an .npz
    for name, raw in bad.items():
        p = tmp_path / name
        p.write_bytes(raw)
        with pytest.raises(TreeFileError) as err:
            load(p)
        assert str(err.value) == (f"{p} is not a readable tree file (not an .npz archive, or one cut "
                                  "short or damaged)")
    # an array header that claims ten billion rows is refused before anything is allocated
    arrays = {"rho.npy": buf.getvalue().replace(b"(3,)", b"(10000000000,)")}
    p = tmp_path / "liar.npz"
    with zipfile.ZipFile(p, "w") as zf:
        for k, v in arrays.items():
            zf.writestr(k, v)
    with pytest.raises(TreeFileError, match="not a readable tree file"):
        load(p)
