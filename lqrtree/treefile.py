"""The tree file (SPEC §5): plain numeric arrays plus one JSON metadata entry with a format version,
written atomically (temporary file, then rename) and read without ever executing code from it.

Arrays: the flat rows of every piece (``t, x0, u0, xd0, S, Sdot, K, rho``; :class:`FlatRows`;
``S`` the TVLQR's cost-to-go, and ``form`` the funnels' forms where some were fitted),
``offsets`` (first row of each piece), ``piece_table`` (per piece: node, next piece, next index,
impact, stationary) and the goal's own arrays (:meth:`lqrtree.goal.Goal.arrays`); ``metadata``:
the system's name and parameters, the build's options and report, the goal's information.

Reading checks everything the policy will lean on (docs/method.md, "Files"), because a file may
come from anywhere: a NaN, a non-definite form, a grid whose time runs backwards or a link out of
the table would otherwise surface as a NaN input, a LinAlgError or an IndexError deep in a
rollout, or as a compiled kernel reading past an array.  Every failure is one
:class:`TreeFileError` in our words (numpy's would tell a user to allow pickles).
"""
from __future__ import annotations

import json
import lzma
import math
import os
import struct
import tempfile
import warnings
import zipfile
import zlib

import numpy as np

from . import __version__
from .closedloop.chain import PIECE_FIELDS, Piece
from .control import GridSolution

FORMAT = "lqrtree-tree"
FORMAT_VERSION = 1
#: the largest magnitude of a stored number, and the inverse of the smallest positive scale or
#: eigenvalue of a form: no build writes one near it, and products of up to six such numbers (a
#: quadratic form of scaled deviations, a level over an eigenvalue) stay finite in float64
LIMIT = 1e50
#: a form is definite when its least eigenvalue exceeds this fraction of its largest (eigvalsh
#: is exact to ~1e-16 of the largest; a walker's forms are conditioned up to ~1e9)
DEFINITE = 1e-13
#: a form is symmetric when S - S' is within this fraction of its largest entry (ours: exactly)
SYMMETRIC = 1e-8
#: a piece's grid is uniform when its steps agree to this fraction (the tracking law reads the
#: step as (t_end - t_0) / (rows - 1); ours agree to ~1e-14)
UNIFORM = 1e-6
#: the most bytes of arrays a file may unpack to (a 1000-node walker tree is ~20 MB)
MAX_BYTES = 1 << 33
#: the largest time on a grid, and the longest a tree's closed loops may take to reach the goal
#: and keep its promise [s]: segments last seconds, and evaluate's and entry's rollouts run that long
MAX_SECONDS = 1e4
#: the shortest grid step [s]: the tracking law's row index, clock over step, must fit an integer
MIN_STEP = 1e-9


class TreeFileError(ValueError):
    """A tree file that is missing, truncated, corrupted or not ours."""


def umask_mode() -> int:
    """The permissions open() gives a new file under the process's umask (0644 under 022)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def write(path: str, pieces: list[Piece], flat, meta: dict, extra: dict) -> None:
    """Write the pieces (their flat rows ``flat``), ``extra`` arrays and ``meta`` to ``path``
    atomically, with the umask's permissions."""
    arrays = {k: getattr(flat, k) for k in PIECE_FIELDS if k not in ("S", "Sdot")}
    arrays["S"], arrays["Sdot"] = flat.cost, flat.cost_dot     # the TVLQR's; the forms where fitted:
    if any(p.form is not None for p in pieces):
        arrays["form"] = flat.form
    arrays["rho"] = flat.rho
    arrays["offsets"] = flat.offsets
    arrays["piece_table"] = np.array(
        [[p.node, p.next_piece, p.next_index, int(p.impact), int(p.stationary)] for p in pieces],
        dtype=np.int64).reshape(-1, 5)
    arrays.update(extra)
    meta = dict(meta, format=FORMAT, format_version=FORMAT_VERSION, version=__version__)
    arrays["metadata"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tree-", suffix=".npz.tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, umask_mode())        # mkstemp's 0600 would hide the file from a group
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# ---- reading ------------------------------------------------------------------------------------
#: what the zip layer raises on a damaged archive or member
_DAMAGE = (zipfile.BadZipFile, OSError, EOFError, ValueError, TypeError, KeyError, struct.error, zlib.error,
           lzma.LZMAError, NotImplementedError, RuntimeError, OverflowError, MemoryError)


def read(path: str) -> tuple[dict, dict]:
    """(arrays, metadata) of the tree file at ``path``: its members read as plain arrays (never
    unpickled), the metadata's format, version and value types checked (:func:`check_meta`)."""
    if not os.path.isfile(path):
        raise TreeFileError(f"no tree file at {path}")
    try:
        with zipfile.ZipFile(path) as zf:
            data = _members(path, zf)
    except TreeFileError:
        raise
    except _DAMAGE:
        raise TreeFileError(f"{path} is not a readable tree file (not an .npz archive, or one cut "
                            "short or damaged)") from None
    raw = data.get("metadata")
    try:
        if raw is None or raw.dtype != np.uint8 or raw.ndim != 1:
            raise ValueError
        meta = json.loads(raw.tobytes().decode("utf-8"))
    except (ValueError, RecursionError):        # UnicodeDecodeError and JSONDecodeError included
        raise TreeFileError(f"{path} has no valid lqrtree metadata") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise TreeFileError(f"{path} is not an lqrtree tree file")
    version = meta.get("format_version")
    if type(version) is not int or version != FORMAT_VERSION:
        raise TreeFileError(f"{path} has tree format version {version!r:.20}, this lqrtree reads "
                            f"version {FORMAT_VERSION}")
    try:
        check_meta(meta)
    except TreeFileError as exc:
        raise TreeFileError(f"{path}: {exc}") from None
    return data, meta


def _members(path: str, zf: zipfile.ZipFile) -> dict:
    """Every member of the archive as an array (np.load's format read by hand: the header's
    shape and dtype are checked against the member's size before anything is allocated, and a
    dtype that holds Python objects is refused before its bytes are read)."""
    data, total = {}, 0
    for info in zf.infolist():
        key = info.filename[:-4] if info.filename.endswith(".npy") else None
        if not key or key in data:
            raise TreeFileError(f"{path} holds an entry {info.filename!r} that is not one plain array")
        total += info.file_size
        if total > MAX_BYTES:
            raise TreeFileError(f"{path} unpacks to more than {MAX_BYTES >> 30} GiB: no tree is that large")
        with zf.open(info) as fh:
            data[key] = _array(path, key, fh, info.file_size)
    return data


def _array(path: str, key: str, fh, size: int) -> np.ndarray:
    fmt = np.lib.format
    version = fmt.read_magic(fh)
    if version not in ((1, 0), (2, 0)):
        raise ValueError(version)
    header = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")      # its warning of a Python 2 header: none of ours
            shape, fortran, dtype = header(fh)
    except Exception:           # numpy's header parser: ValueError, SyntaxError, tokenize's TokenError
        raise ValueError("array header") from None
    if dtype.hasobject:
        raise TreeFileError(f"{path}: entry {key!r} holds Python objects (a pickle); a tree file "
                            "holds plain arrays only, and this one is not loaded")
    count = math.prod(shape)
    nbytes = count * dtype.itemsize
    if min(shape, default=0) < 0 or fh.tell() + nbytes != size:
        raise ValueError(size)
    buf = fh.read(nbytes)
    if len(buf) != nbytes or fh.read(1):      # reading to the end checks the member's CRC
        raise ValueError(size)
    return np.frombuffer(buf, dtype=dtype, count=count).reshape(shape, order="F" if fortran else "C").copy()


def check_meta(meta: dict) -> None:
    """The types of the metadata's entries that loading, the policy and the CLI read (values
    they hand on, such as the system's parameters, are checked where they are used)."""
    kinds = {"version": str, "system": str, "system_params": dict, "goal": dict,
             "build_options": dict, "build_report": dict, "system_description": dict}
    for key, kind in kinds.items():
        if key in meta and not isinstance(meta[key], kind):
            raise TreeFileError(f"metadata {key!r} must be a {'mapping' if kind is dict else 'string'}, "
                                f"got {type(meta[key]).__name__}")
    if "system" not in meta:
        raise TreeFileError("metadata names no system")
    for key, value in meta.get("system_params", {}).items():
        if not _array_like(value):
            raise TreeFileError(f"metadata 'system_params' entry {key!r} must be a number, an array of "
                                "numbers or a region of them")
    if "goal_core_level" in meta:
        number(meta["goal_core_level"], "metadata 'goal_core_level'", positive=True)
    info = meta.get("goal", {})
    if "period_s" in info:
        number(info["period_s"], "the goal's period_s", positive=True)
    basin = info.get("basin")
    if isinstance(basin, dict) and "periods" in basin:
        p = basin["periods"]
        if type(p) is not int or not 0 <= p <= 10 ** 6:
            raise TreeFileError(f"the goal's basin periods must be a whole number 0..1000000, got {p!r}")
    check_entry(meta.get("build_options", {}).get("entry", {}))


def check_entry(entry) -> None:
    """The entry settings a build recorded (``build_options.entry``, which the policy uses):
    whole numbers of candidates and loops per batch, positive check period, slack >= 0, shifts
    finite numbers [s]."""
    if not isinstance(entry, dict):
        raise TreeFileError(f"metadata 'build_options' entry 'entry' must be a mapping, got {type(entry).__name__}")
    for key in ("candidates", "batch"):
        v = entry.get(key, 1)
        if type(v) is not int or not 1 <= v <= 10 ** 7:
            raise TreeFileError(f"the recorded entry {key} must be a whole number 1..10000000, got {v!r}")
    number(entry.get("check_s", 1.0), "the recorded entry check_s", positive=True)
    if number(entry.get("slack_s", 0.0), "the recorded entry slack_s") < 0:
        raise TreeFileError("the recorded entry slack_s must be >= 0")
    shifts = entry.get("shifts_s", [])
    if not isinstance(shifts, list) or len(shifts) > 16:
        raise TreeFileError(f"the recorded entry shifts_s must be a list of at most 16 numbers, got {shifts!r:.40}")
    for v in shifts:
        number(v, "a recorded entry shift")
    group = entry.get("group", 0)
    if type(group) is not int or not 0 <= group <= 10 ** 7:
        raise TreeFileError(f"the recorded entry group must be a whole number 0..10000000, got {group!r}")
    unknown = sorted(set(entry) - {"candidates", "batch", "check_s", "slack_s", "shifts_s", "group"})
    if unknown:
        raise TreeFileError(f"the recorded entry has an unknown setting {unknown[0]!r}")


def _array_like(v, region: bool = True) -> bool:
    """A list that is a rectangular array of numbers, or (once) a mapping of such lists and
    scalars; scalars pass (the system checks its own numbers, with its own names for them)."""
    if isinstance(v, dict):
        return region and all(_array_like(x, False) for x in v.values())
    if isinstance(v, list):
        try:
            np.array(v, dtype=float)
        except (ValueError, TypeError, OverflowError):
            return False
    return True


def number(v, what: str, positive: bool = False) -> float:
    """A JSON number that is finite (and > 0 where ``positive``), within LIMIT."""
    if type(v) not in (int, float) or not abs(v) <= LIMIT or (positive and not v > 0):
        raise TreeFileError(f"{what} must be a finite {'positive ' if positive else ''}number, got {v!r}")
    return float(v)


# ---- arrays ---------------------------------------------------------------------------------------
def floats(data: dict, key: str, shape: tuple) -> np.ndarray:
    """data[key] as float64, checked: floating point, of ``shape`` (None: any length), every
    value finite and within LIMIT."""
    a = data[key]
    if not np.issubdtype(a.dtype, np.floating) or not _shaped(a, shape):
        raise TreeFileError(f"array {key!r} is malformed (dtype {a.dtype}, shape {a.shape})")
    with np.errstate(over="ignore"):
        a = a.astype(np.float64)               # float16/32 widened, float128 narrowed (to inf if huge)
    if not np.all(np.abs(a) <= LIMIT):
        raise TreeFileError(f"array {key!r} holds a value that is NaN, infinite or beyond {LIMIT:g}")
    return a


def ints(data: dict, key: str, shape: tuple) -> np.ndarray:
    """data[key] as int64, checked: integer, of ``shape``, within int64."""
    a = data[key]
    if (not np.issubdtype(a.dtype, np.integer) or not _shaped(a, shape)
            or (a.dtype == np.uint64 and a.size and a.max() > np.iinfo(np.int64).max)):
        raise TreeFileError(f"array {key!r} is malformed (dtype {a.dtype}, shape {a.shape})")
    return a.astype(np.int64)


def _shaped(a: np.ndarray, shape: tuple) -> bool:
    return a.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, a.shape))


def check_forms(S: np.ndarray, what: str, definite: np.ndarray | None = None) -> None:
    """Forms S (R, k, k) symmetric and positive definite on the rows ``definite`` (default all),
    nonsingular on the others (every row's inverse gives its funnel slice's bounding box), to
    working precision: every eigenvalue's magnitude above DEFINITE times the largest and 1/LIMIT."""
    if not len(S):
        return
    scale = np.abs(S).max(axis=(1, 2))
    if np.any(np.abs(S - np.swapaxes(S, 1, 2)).max(axis=(1, 2)) > SYMMETRIC * scale):
        raise TreeFileError(f"{what} is not symmetric")
    ev = np.linalg.eigvalsh(S)
    floor = np.maximum(DEFINITE * np.abs(ev).max(axis=1), 1 / LIMIT)
    pd = ev[:, 0] > floor
    ok = pd if definite is None else np.where(definite, pd, np.abs(ev).min(axis=1) > floor)
    if not np.all(ok):
        k = int(np.argmin(ok))
        raise TreeFileError(f"{what} is not positive definite (row {k})" if definite is None or definite[k]
                            else f"{what} is singular (row {k})")


def check_grid(t: np.ndarray, what: str, offsets: np.ndarray | None = None) -> None:
    """Each piece's grid (rows ``offsets[i]:offsets[i+1]``; default one piece) increasing in
    equal steps of at least MIN_STEP, its times within MAX_SECONDS (vectorised: a tree has
    thousands of pieces)."""
    offs = np.array([0, len(t)]) if offsets is None else offsets
    first, last = offs[:-1], offs[1:] - 1
    d = np.diff(t)
    inner = np.ones(len(d), dtype=bool)
    inner[last[:-1]] = False                    # the steps from one piece to the next
    lo = np.minimum.reduceat(np.where(inner, d, np.inf), first)
    hi = np.maximum.reduceat(np.where(inner, d, -np.inf), first)
    mean = (t[last] - t[first]) / (last - first)
    bad = ~((lo >= MIN_STEP) & (hi - lo <= UNIFORM * mean))
    if np.any(bad):
        where = what if offsets is None else f"{what} {int(np.argmax(bad))}"
        raise TreeFileError(f"{where}: its grid's times must increase in equal steps of {MIN_STEP:g} s or more")
    if not np.all(np.abs(t) <= MAX_SECONDS):
        raise TreeFileError(f"{what}: times beyond {MAX_SECONDS:g} s")


def pieces_of(data: dict, system) -> list[Piece]:
    """The pieces stored in ``data`` for ``system``, every array checked: shapes against its n
    states and m inputs, finite values, each piece's grid, the forms S (definite where rho > 0),
    rho >= 0, and the piece table's links (:func:`check_links`)."""
    n, m = system.n, system.m
    offs = ints(data, "offsets", (None,))
    if len(offs) < 2 or offs[0] != 0 or np.any(np.diff(offs) < 2):
        raise TreeFileError("piece offsets are malformed (pieces of at least two rows, in order)")
    table = ints(data, "piece_table", (len(offs) - 1, 5))
    G = int(offs[-1])
    shapes = {"t": (G,), "x0": (G, n), "u0": (G, m), "xd0": (G, n), "S": (G, n, n),
              "Sdot": (G, n, n), "K": (G, m, n), "rho": (G,)}
    a = {k: floats(data, k, shp) for k, shp in shapes.items()}
    check_links(table, np.diff(offs), stationary_goal=system.x_goal is not None, impacts=bool(system.hybrid))
    check_grid(a["t"], "piece", offs)
    if np.any(a["rho"] < 0):
        raise TreeFileError("array 'rho' holds a negative funnel level")
    if not np.all(a["rho"][:offs[1]] > 0):
        raise TreeFileError("the goal's piece must have a funnel (rho > 0) on every row")
    check_forms(a["S"], "array 'S'", a["rho"] > 0)
    form = floats(data, "form", (G, n, n)) if "form" in data else None
    if form is not None:
        check_forms(form, "array 'form'", a["rho"] > 0)
    pieces = []
    for i, (node, nxt, nidx, imp, stat) in enumerate(table):
        lo, hi = offs[i], offs[i + 1]
        sol = GridSolution(*(a[k][lo:hi] for k in PIECE_FIELDS))
        fitted = None if form is None or np.array_equal(form[lo:hi], sol.S) else form[lo:hi]
        pieces.append(Piece(sol, a["rho"][lo:hi], int(node), int(nxt), int(nidx), bool(imp), bool(stat), fitted))
    return pieces


def check_links(table: np.ndarray, lengths: np.ndarray, stationary_goal: bool | None = None,
                impacts: bool = True) -> None:
    """Piece links that every query can follow: the goal (node 0) the first piece alone and
    handing over to itself, stationary exactly when the system's goal is a fixed point
    (``stationary_goal``; None: either); branch nodes numbered in the order they were added,
    each piece handing over to an existing row of an older node (or of a later piece of its own
    node); flags 0 or 1, impacts only where the system has them.  A link out of the table, or one
    that loops, would otherwise surface as an IndexError or a wrong time-to-go deep in the policy."""
    node, nxt, nidx, imp, stat = table.T
    P = len(table)
    if node[0] != 0 or np.any(node[1:] < 1) or np.any(np.diff(node) < 0) or np.any(np.diff(node) > 1):
        raise TreeFileError("piece table: nodes must count up from the goal (0, the first piece alone) in order")
    if np.any((imp != 0) & (imp != 1)) or np.any((stat != 0) & (stat != 1)):
        raise TreeFileError("piece table: impact and stationary flags must be 0 or 1")
    if not impacts and np.any(imp != 0):
        raise TreeFileError("piece table: impact flags on a system without impacts")
    if np.any(nxt < 0) or np.any(nxt >= P):
        raise TreeFileError(f"piece table: next_piece out of range 0..{P - 1}")
    if np.any(nidx < 0) or np.any(nidx >= lengths[nxt]):
        raise TreeFileError("piece table: next_index beyond the grid of its next piece")
    if nxt[0] != 0:
        raise TreeFileError("piece table: the goal's piece must hand over to itself")
    if stationary_goal is not None and bool(stat[0]) != stationary_goal:
        raise TreeFileError("piece table: the goal's piece must be stationary for a fixed point, "
                            "and only then")
    branch = node > 0
    forward = (node[nxt] < node) | ((node[nxt] == node) & (nxt > np.arange(P)))
    if np.any(branch & ~forward):
        raise TreeFileError("piece table: a branch piece must hand over to an older node or "
                            "to a later piece of its own")
    if np.any(stat[branch] != 0):
        raise TreeFileError("piece table: only the goal's piece can be stationary")
