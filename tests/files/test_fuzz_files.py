"""No tree file can crash the policy (issue 25): real tree files, mutated in many seeded ways, either
load into a tree whose ``controller()`` and ``contains`` work on a few states (finite inputs of the
system's shape, a bool) or fail with one ``TreeFileError`` naming the file; never another
exception, never a hang (a time limit per case); and ``lqrtree evaluate`` on each kind of bad file
prints one ``error:`` line and exits 2.

The trees are cheap on purpose (the whole module runs in well under a minute): a five-iteration
pendulum build, and the walker's gait from periodic collocation with its periodic TVLQR, as a goal
by its clock (with a core and a two-piece branch through a strike).
"""
import io
import json
import os
import signal
import subprocess
import sys
import warnings
import zipfile

import numpy as np
import pytest

from lqrtree.control import GridSolution
from lqrtree.goal import CycleGoal
from lqrtree.goal.gait import GaitOptions, find_limit_cycle
from lqrtree.goal.riccati import periodic_tvlqr
from lqrtree.planner import build, build_options
from lqrtree.systems import get_system
from lqrtree.systems.compass_gait import CompassGait
from lqrtree.tree import Tree, TreeFileError, load

#: seconds a case may take (load, controller, contains) before it counts as a hang
CASE_S = 10.0


# ---- the trees ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """{kind: path} of the two trees' files."""
    d = tmp_path_factory.mktemp("fuzz")
    out = {}
    pend = get_system("pendulum")
    out["pendulum"] = _save(build(pend, build_options(pend, max_iter=5, seed=1))[0], d / "pendulum.npz")
    cg = get_system("compass-gait")
    sol, _ = periodic_tvlqr(cg, find_limit_cycle(cg, GaitOptions()))
    G = len(sol.t)
    clock = Tree(cg, goal=CycleGoal(sol, np.full(G, 0.01), (sol.S, 0.005),
                                    {"period_s": float(sol.t[-1]), "basin": {"periods": 2}}))
    cut = lambda a, b: GridSolution(*(getattr(sol, k)[a:b] for k in ("t", "x0", "u0", "xd0", "S", "Sdot", "K")))
    # a branch through a strike: the gait's last rows, then its first, handing over to the goal,
    # its funnel's forms fitted (here: twice the TVLQR's, the arrays, not a certificate)
    A, B = cut(G - 40, G), cut(0, 30)
    clock.add_node([A, B], [np.full(40, 0.01), np.full(30, 0.01)], 30, impacts=[True], forms=[2 * A.S, 2 * B.S])
    clock.commit = True
    out["walker"] = _save(clock, d / "walker.npz")
    with pytest.MonkeyPatch.context() as mp:
        _short_entry(mp)
        for path in out.values():      # the kernels compile here (a minute where numba's cache is
            assert check(path, np.random.default_rng(0), limit=None) == "loaded"   # cold), not in a case
    return out


def _save(tree, path):
    tree.save(path)
    return str(path)


# ---- mutations ----------------------------------------------------------------------------------
def _npz(arrays: dict, meta) -> bytes:
    """The file of ``arrays`` with ``meta`` as its metadata (JSON text, bytes, or an array)."""
    if isinstance(meta, np.ndarray):
        arrays = dict(arrays, metadata=meta)
    elif meta is not None:
        raw = meta if isinstance(meta, bytes) else json.dumps(meta).encode()
        arrays = dict(arrays, metadata=np.frombuffer(raw, dtype=np.uint8))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


_ODD = [np.nan, np.inf, -np.inf, 1e300, -1e300, 1e60, 1e40, -1e40, 0.0, -1.0, 1e-40, 1e-300, 2.0 ** 62]
_WRONG = [None, [], {}, "x", 1, 1.5, True, float("nan"), float("inf"), -1, 0, 10 ** 400, [1, 2], {"a": 1}]


def _dtype_variants(a: np.ndarray):
    with np.errstate(over="ignore", invalid="ignore"):
        for kind in (np.int64, np.int8, np.uint64, bool, np.float32, np.float16, np.longdouble,
                     np.complex128, str, "S8"):
            yield np.dtype(kind).name, a.astype(kind)
    yield "datetime64", np.zeros(a.shape, "datetime64[s]")


def _array_mutations(arrays: dict, rng: np.random.Generator):
    """(name, arrays) pairs: each array removed, reshaped, set to odd values, of other dtypes."""
    keys = sorted(arrays)
    for k in keys:
        a = arrays[k]
        yield f"{k}: removed", {j: v for j, v in arrays.items() if j != k}
        shapes = [("one row fewer", a[:-1]), ("a row more", np.concatenate([a, a[-1:]]) if a.ndim else a),
                  ("flattened", a.reshape(-1)), ("an axis more", a[None]), ("a scalar", np.asarray(a.flat[0])),
                  ("empty", a[:0])]
        if a.ndim >= 2:
            shapes.append(("transposed", np.swapaxes(a, 0, -1)))
        for what, b in shapes:
            yield f"{k}: {what}", dict(arrays, **{k: b})
        if a.dtype.kind == "f" and a.size:
            for v in (_ODD if rng.uniform() < 0.5 else rng.choice(_ODD, 4)):
                b = a.copy()
                b.flat[rng.integers(a.size)] = v
                yield f"{k}: one value {v:g}", dict(arrays, **{k: b})
            for what, b in (("scaled by 1e200", a * 1e200), ("negated", -a), ("zeros", np.zeros_like(a)),
                            ("rows reversed", a[::-1].copy()), ("all NaN", np.full_like(a, np.nan))):
                yield f"{k}: {what}", dict(arrays, **{k: b})
        if a.dtype.kind in "iu" and a.size:
            P = len(arrays["piece_table"])
            for v in (-1, 0, 1, P, P + 1, len(arrays["rho"]), 2 ** 62, -2 ** 63):
                b = a.copy()
                b.flat[rng.integers(a.size)] = v
                yield f"{k}: one entry {v}", dict(arrays, **{k: b})
        if k != "metadata" and rng.uniform() < 0.6:
            for what, b in _dtype_variants(a):
                yield f"{k}: as {what}", dict(arrays, **{k: b})
    obj = np.empty(2, dtype=object)
    obj[:] = [1, "two"]
    yield "rho: an object array", dict(arrays, rho=obj)
    yield "an extra array", dict(arrays, extra=np.arange(3.0))


def _form_mutations(arrays: dict, rng: np.random.Generator):
    """Forms made asymmetric, indefinite, singular or tiny on a random row; grids broken."""
    for k in [k for k in ("S", "form", "goal_core_S") if k in arrays]:
        S = arrays[k]
        r = int(rng.integers(len(S)))
        for what, f in (("asymmetric", lambda A: A + np.triu(np.ones_like(A), 1) * np.abs(A).max()),
                        ("negated", lambda A: -A), ("singular", lambda A: A * np.eye(len(A))[0][:, None]),
                        ("tiny", lambda A: A * 1e-300), ("zeros", np.zeros_like),
                        ("indefinite", lambda A: A - 2 * np.linalg.eigvalsh(A).max() * np.outer(*[np.eye(len(A))[0]] * 2))):
            b = S.copy()
            b[r] = f(S[r])
            yield f"{k}: row {r} {what}", dict(arrays, **{k: b})
    offs = arrays["offsets"]
    for k in [k for k in ("t", "tv_t") if k in arrays]:
        for p in range(min(len(offs) - 1, 3)) if k == "t" else [0]:
            lo, hi = (offs[p], offs[p + 1]) if k == "t" else (0, len(arrays[k]))
            for what, f in (("reversed", lambda t: t[::-1]), ("constant", lambda t: np.full_like(t, t[0])),
                            ("one time moved", lambda t: np.where(np.arange(len(t)) == len(t) // 2, t[0], t)),
                            ("uneven", lambda t: t * (1 + 0.1 * np.linspace(0, 1, len(t)))),
                            ("scaled by 1e50", lambda t: t * 1e50), ("scaled by 1e-40", lambda t: t * 1e-40),
                            ("shifted by 1e6", lambda t: t + 1e6)):
                b = arrays[k].copy()
                b[lo:hi] = f(b[lo:hi])
                yield f"{k}: piece {p} {what}", dict(arrays, **{k: b})
    table = arrays["piece_table"]
    for col, name in enumerate(("node", "next_piece", "next_index", "impact", "stationary")):
        for v in (-1, 1, 2, len(table), 10 ** 6):
            b = table.copy()
            b[rng.integers(len(b)), col] = v
            yield f"piece_table: {name} {v}", dict(arrays, piece_table=b)
        b = table.copy()
        b[0, col] = 1 - min(b[0, col], 1)
        yield f"piece_table: the goal's {name} toggled", dict(arrays, piece_table=b)


def _set(meta: dict, path: tuple, value):
    m = json.loads(json.dumps(meta))
    d = m
    for k in path[:-1]:
        if not isinstance(d.get(k), dict):
            d[k] = {}
        d = d[k]
    if value is _DEL:
        d.pop(path[-1], None)
    else:
        d[path[-1]] = value
    return m


_DEL = object()


def _meta_mutations(meta: dict, rng: np.random.Generator):
    """(name, metadata) pairs: JSON broken, of other types, keys removed or of wrong types."""
    text = json.dumps(meta).encode()
    yield "metadata: JSON cut short", text[: len(text) // 2]
    yield "metadata: not UTF-8", b"\xff\xfe" + text
    yield "metadata: nested 100000 deep", b"[" * 100000 + b"]" * 100000
    yield "metadata: a 5000-digit number", b'{"format": ' + b"9" * 5000 + b"}"
    yield "metadata: a float array", np.arange(4.0)
    yield "metadata: 2-D", np.frombuffer(text[: len(text) // 2 * 2], np.uint8).reshape(2, -1)
    yield "metadata: removed", None
    for top in ([], "tree", 3, None):
        yield f"metadata: {top!r}", json.dumps(top).encode()
    for k in sorted(meta):
        yield f"metadata {k}: removed", _set(meta, (k,), _DEL)
        for v in (_WRONG if rng.uniform() < 0.35 else [_WRONG[i] for i in rng.choice(len(_WRONG), 3, replace=False)]):
            yield f"metadata {k}: {v!r:.20}", _set(meta, (k,), v)
    for v in (0, 2, "1", 1.0, True):
        yield f"metadata format_version: {v!r}", _set(meta, ("format_version",), v)
    for name in ("cart-pole", "compass-gait", "pendulum", "quadrotor"):
        yield f"metadata system: {name}", _set(meta, ("system",), name)
    for k in sorted(meta.get("system_params", {})):
        for v in rng.choice(np.array(_WRONG + [1e300, -5.0, [[1.0]], {"low": [0], "high": "x"}], dtype=object), 3):
            yield f"system_params {k}: {v!r:.20}", _set(meta, ("system_params", k), v)
    yield "system_params: an unknown one", _set(meta, ("system_params", "wheels"), 4)
    for path in (("goal",), ("goal", "period_s"), ("goal", "basin"), ("goal", "basin", "periods"),
                 ("goal_core_level",), ("build_options",), ("build_options", "entry"),
                 ("build_options", "entry", "candidates"), ("build_options", "entry", "group"), ("build_report",), ("lookup",), ("branch_funnels",)):
        for v in (-1, 0, 1e9, 10 ** 9, 1e300, float("nan"), "x", [], True, None):
            yield f"metadata {'.'.join(path)}: {v!r}", _set(meta, path, v)


def _byte_mutations(raw: bytes, rng: np.random.Generator):
    for cut in sorted(rng.choice(len(raw), 8, replace=False)) + [0, 1, len(raw) - 1, len(raw) - 22]:
        yield f"cut at byte {cut}", raw[:cut]
    for flips in (1, 1, 1, 1, 1, 1, 3, 20, 200):
        b = bytearray(raw)
        for i in rng.integers(0, len(raw), flips):
            b[i] ^= int(rng.integers(1, 256))
        yield f"{flips} bytes flipped", bytes(b)
    # array headers of members over 8 kB: zipfile checks a smaller member's CRC on its first read
    heads = [i for i in range(len(raw)) if raw.startswith(b"\x93NUMPY", i)]
    heads = [h for h, nxt in zip(heads, heads[1:] + [len(raw)]) if nxt - h > 8192]
    for i in rng.choice(heads, 6) if heads else []:
        b = bytearray(raw)
        b[i + int(rng.integers(6, 80))] ^= int(rng.integers(1, 256))
        yield "an array header flipped", bytes(b)
    for what, old, new in (("unclosed", b"}", b" "), ("with a list for its shape", b"'shape': (", b"'shape': [")):
        for i in [raw.index(old, h) for h in heads[:1]]:
            yield f"an array header {what}", raw[:i] + new + raw[i + len(old):]
    tail = bytearray(raw)
    for i in rng.integers(len(raw) - 300, len(raw), 2):
        tail[i] ^= 0xFF
    yield "the central directory flipped", bytes(tail)
    yield "a text file", b"hello, this is not a tree\n"
    yield "random bytes", rng.bytes(4096)
    yield "an empty file", b""
    yield "a .npy file", _npy(np.arange(5.0))
    yield "zip of a text file", _zip({"notes.txt": b"hi"})
    yield "zip with a member cut short", _zip({"rho.npy": _npy(np.ones(100))[:-16]})
    yield "zip whose array header lies about its size", _zip({"rho.npy": _npy(np.ones(100)).replace(b"(100,)", b"(10000000000,)")})
    yield "zip with a deflated member", _zip({"rho.npy": _npy(np.ones(100))}, zipfile.ZIP_DEFLATED)


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def _zip(members: dict, method=zipfile.ZIP_STORED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", method) as zf:
        for k, v in members.items():
            zf.writestr(k, v)
    return buf.getvalue()


def mutations(path: str, seed: int, arrays_n: int = 60, meta_n: int = 50):
    """(name, file bytes) of the tree file at ``path``, seeded: every byte-level and form or link
    mutation, and ``arrays_n`` of the array and ``meta_n`` of the metadata mutations drawn."""
    rng = np.random.default_rng(seed)
    raw = open(path, "rb").read()
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(bytes(arrays.pop("metadata")).decode())
    draw = lambda items, k: [items[i] for i in sorted(rng.choice(len(items), min(k, len(items)), replace=False))]
    yield from _byte_mutations(raw, rng)
    for name, a in _form_mutations(arrays, rng):
        yield name, _npz(a, meta)
    for name, a in draw(list(_array_mutations(arrays, rng)), arrays_n):
        yield name, _npz(a, meta)
    for name, m in draw(list(_meta_mutations(meta, rng)), meta_n):
        yield name, _npz(arrays, m)


# ---- the check --------------------------------------------------------------------------------
class _Hung(Exception):
    pass


def _alarm(signum, frame):
    raise _Hung()


def _states(tree, rng) -> np.ndarray:
    """A few states to ask the tree about: nominal rows, near them, and anywhere in its region."""
    fl = tree.flat()
    row = fl.x0[rng.integers(0, len(fl.x0), 1)]
    return np.concatenate([row, row + 0.05 * rng.standard_normal(row.shape),
                           tree.system.sample_states(tree.system.sample_region, rng, 1)])


def check(path: str, rng, limit: float | None = CASE_S) -> str:
    """"loaded" when the file at ``path`` loads into a working tree, "refused" when it fails with
    a one-line TreeFileError naming it; else what went wrong (``limit``: seconds it may take)."""
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, limit or 0)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")      # no NaN or overflow on the way, nothing printed
            try:
                tree = load(path)
            except TreeFileError as exc:
                msg = str(exc)
                if path not in msg or "\n" in msg or "allow_pickle" in msg:
                    return f"message {msg!r}"
                return "refused"
            m = tree.system.m
            for x in _states(tree, rng):
                if not isinstance(tree.contains(x), (bool, np.bool_)):
                    return "contains gave no bool"
                ctrl = tree.controller()
                ctrl.reset()
                for k in range(3):
                    u = ctrl(0.002 * k, x)
                    if np.shape(u) != (m,) or not np.all(np.isfinite(u)):
                        return f"controller gave {u!r}"
    except _Hung:
        return f"no answer within {CASE_S:g} s"
    except Exception as exc:            # the point of the test: any other exception is a crash
        return f"{type(exc).__name__}: {exc}"[:300]
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    return "loaded"


def _short_entry(monkeypatch):
    """The walker's entry by simulation as one 10 ms rollout per candidate: the entry path runs on
    every mutation without its seconds of rollouts."""
    monkeypatch.setattr(CompassGait, "entry_defaults", {"check_s": 0.01, "slack_s": 0.0})


@pytest.fixture
def short_entry(monkeypatch):
    _short_entry(monkeypatch)


@pytest.mark.parametrize("kind, seed", [("pendulum", 0), ("walker", 1)])
def test_no_mutated_file_crashes_the_policy(kind, seed, files, tmp_path, short_entry):
    cases = list(mutations(files[kind], seed))
    assert len(cases) >= 100
    rng = np.random.default_rng(seed)
    failures, loaded = [], 0
    for k, (name, raw) in enumerate(cases):
        p = str(tmp_path / f"case{k}.npz")
        with open(p, "wb") as fh:
            fh.write(raw)
        outcome = check(p, rng)
        loaded += outcome == "loaded"
        if outcome not in ("loaded", "refused"):
            failures.append(f"{name}: {outcome}")
        os.unlink(p)
    assert not failures, f"{len(failures)} of {len(cases)} mutations crashed:\n" + "\n".join(failures)
    # the policy ran on mutated trees, not only the loader on files it refused
    assert loaded >= 0.1 * len(cases)


def _arrays_meta(path):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, json.loads(bytes(arrays.pop("metadata")).decode())


def test_the_goals_own_arrays_are_checked(files, tmp_path):
    """A walker's core form and level and its goal's information: each edit one the policy could
    not run, each refused with its words; a retired goal's file is refused by name."""
    clock, cm = _arrays_meta(files["walker"])
    core = clock["goal_core_S"].copy()
    core[5] = -core[5]
    stationary = clock["piece_table"].copy()
    stationary[0, 4] = 1                                    # a walker's goal as a fixed point's
    cases = [(dict(clock, goal_core_S=core), cm, r"core form 'goal_core_S' is not positive definite \(row 5\)"),
             (dict(clock, goal_core_S=core[:-1]), cm, r"'goal_core_S' is malformed"),
             (clock, {k: v for k, v in cm.items() if k != "goal_core_level"}, "the goal's core has no level"),
             (clock, dict(cm, goal={"basin": {"periods": "two"}}), "basin periods must be a whole number"),
             (clock, dict(cm, goal={"period_s": float("nan")}), "period_s must be a finite positive number"),
             (clock, dict(cm, goal={"period_s": 1e6, "basin": {"periods": 100}}), "would take .* s"),
             (dict(clock, piece_table=stationary), cm, "stationary for a fixed point, and only then"),
             (dict(clock, tv_t=clock["goal_core_S"][:, 0, 0]), cm, "phase-indexed or section goal, retired"),
             (dict(clock, sec_Q=np.eye(3)), cm, "phase-indexed or section goal, retired")]
    for k, (arrays, meta, needle) in enumerate(cases):
        p = tmp_path / f"bad{k}.npz"
        p.write_bytes(_npz(arrays, meta))
        with pytest.raises(TreeFileError, match=needle) as err:
            load(p)
        assert str(p) in str(err.value)
    for arrays, meta in ((clock, cm),):  # the file itself loads
        p = tmp_path / "good.npz"
        p.write_bytes(_npz(arrays, meta))
        assert load(p).goal.kind == "limit cycle"


def test_evaluate_on_a_bad_file_says_one_line_and_exits_2(files, tmp_path):
    """Each kind of bad file through the CLI: one ``error:`` line naming the file, exit 2, no
    traceback and none of numpy's words."""
    raw = open(files["pendulum"], "rb").read()
    arrays, meta = _arrays_meta(files["pendulum"])
    S = arrays["S"].copy()
    S[40] = -S[40]
    obj = np.empty(1, dtype=object)
    obj[0] = {"a": 1}
    bad = {"text": b"hello, not a tree\n", "cut": raw[: len(raw) // 3], "nan": _npz(dict(arrays, rho=arrays["rho"] * np.nan), meta),
           "indefinite": _npz(dict(arrays, S=S), meta), "version": _npz(arrays, dict(meta, format_version=2)),
           "pickle": _npz(dict(arrays, rho=obj), meta)}
    env = dict(os.environ, LQRTREE_NUMBA="0")               # the imports alone: no compiled kernel is run
    for name, data in bad.items():
        p = tmp_path / f"{name}.npz"
        p.write_bytes(data)
        r = subprocess.run([sys.executable, "-m", "lqrtree", "evaluate", str(p), "--samples", "2", "--seed", "0", "--quiet"],
                           capture_output=True, text=True, timeout=120, env=env)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2, (name, r.stderr)
        assert len(lines) == 1 and lines[0].startswith(f"error: {p}"), (name, r.stderr)
        assert "Traceback" not in r.stderr and "allow_pickle" not in r.stderr and r.stdout == "", name
