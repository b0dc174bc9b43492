"""What lqrtree derives from a model's definition: straight-line programs, cached on disk.

Each program is plain Python text over the inputs ``x0, x1, ...`` (the state), ``u0, ...`` (the
input), ``p0, ...`` (the parameters) and ``xp0, ...`` (a previous sample of the state):
``lines`` of assignments and the outputs' expressions.  Both printers, numpy's vectorised one
(:mod:`lqrtree.systems.model`) and numba's one state at a time (:mod:`lqrtree.kernels.generate`),
bind those inputs and paste the same text, so the two compute the same numbers.

* f, the guard, the reset and the logical tests (which side of the guard strikes, a fall, a strike
  seen in a state stream) are the definition's own operations in its order (:mod:`.trace`):
  the floating-point arithmetic its author wrote.
* The Jacobians of f (in x and u), the guard's gradient and the reset's Jacobian are exact:
  sympy differentiates the definition (replayed onto its symbols) and ``sympy.cse`` hoists the
  common subexpressions of all entries of a matrix; zero entries are left out.

Deriving takes sympy a few seconds for a four-state model, so the result is kept as JSON in
:func:`cache_dir`, keyed by a hash of the recorded definition and of this module's source: a
definition or a generator that changes gets new programs, and nothing stale is ever read.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import tempfile

from . import trace
from .trace import LOGICAL, Program, emit, replay

#: (name, inputs, smooth): the definitions a model may have; smooth ones get derivatives
PARTS = {"dynamics": ("xu", True), "impact_guard": ("x", True), "impact_reset": ("x", True),
         "impact_active": ("x", False), "fall": ("x", False), "impact_seen": ("px", False)}


def cache_dir() -> str:
    """Where generated programs and kernels live (numba's machine code for them beside them, in
    ``__pycache__``): ``$LQRTREE_CACHE_DIR``, else ``$XDG_CACHE_HOME/lqrtree`` (``~/.cache/lqrtree``),
    else a folder in the temporary directory."""
    env = os.environ.get("LQRTREE_CACHE_DIR")
    user = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"),
                        "lqrtree")
    for d in ([env] if env else []) + [user, os.path.join(tempfile.gettempdir(), "lqrtree-cache")]:
        try:
            os.makedirs(d, exist_ok=True)
            if os.access(d, os.W_OK):
                return d
        except OSError:
            continue
    raise OSError("no writable cache directory for lqrtree's generated code (set LQRTREE_CACHE_DIR)")


def write_atomic(path: str, text: str) -> None:
    """Write a file whole or not at all (two processes may generate the same file at once)."""
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def source_hash(*paths: str) -> str:
    h = hashlib.sha256()
    for p in paths:
        with open(p, "rb") as fh:
            h.update(fh.read())
    return h.hexdigest()


def _ref(kind: str, i: int) -> str:
    return f"{kind}{i}"


def traced_programs(model_cls) -> tuple[dict, str]:
    """Record each definition the class has (its ``PARTS``) with symbolic arguments; returns
    ({part: (program, outputs)}, the canonical text that identifies them)."""
    n, m = len(model_cls.states), len(model_cls.inputs)
    out, text = {}, [repr((n, m, tuple(model_cls.parameters)))]
    for part, (args, _) in PARTS.items():
        fn = getattr(model_cls, part, None)
        if fn is None:
            continue
        prog = Program()
        proxy = _Parameters(model_cls, prog.inputs("p", len(model_cls.parameters)))
        x = prog.inputs("x", n)
        call = {"xu": lambda: fn(proxy, x, prog.inputs("u", m)), "x": lambda: fn(proxy, x),
                "px": lambda: fn(proxy, prog.inputs("xp", n), x)}[args]
        res = call()
        want = n if part in ("dynamics", "impact_reset") else 1
        vals = list(res) if want > 1 or isinstance(res, (list, tuple)) else [res]
        if len(vals) != want:
            raise ValueError(f"{model_cls.__name__}.{part} returns {len(vals)} values, expected {want}")
        outs = prog.outputs(vals)
        if PARTS[part][1] and any(prog.nodes[i][0] in LOGICAL for i in outs):
            raise ValueError(f"{model_cls.__name__}.{part} must be arithmetic, not a comparison")
        out[part] = (prog, outs)
        text.append(part + ":" + prog.text(outs))
    return out, "\n".join(text)


class _Parameters:
    """The ``self`` a definition is traced with: its parameters as symbols, its other methods
    (helpers) bound to it, its other class attributes as they are."""

    def __init__(self, cls, pvars):
        self.__dict__["_cls"] = cls
        self.__dict__.update(zip(cls.parameters, pvars))

    def __getattr__(self, name):
        try:
            v = getattr(self._cls, name)
        except AttributeError:
            raise AttributeError(f"a definition of {self._cls.__name__} reads its parameters and class "
                                 f"attributes; {name!r} is neither") from None
        return v.__get__(self) if callable(v) and hasattr(v, "__get__") else v


def programs(model_cls, traced: tuple | None = None) -> dict:
    """The straight-line programs of a model class (cached on disk: :func:`cache_dir`);
    ``traced``: :func:`traced_programs`' result, where the caller has it."""
    traced, text = traced or traced_programs(model_cls)
    key = hashlib.sha256((text + source_hash(__file__, trace.__file__)).encode()).hexdigest()[:20]
    path = os.path.join(cache_dir(), f"model-{key}.json")     # the same definition: the same file
    try:
        with open(path) as fh:
            return json.load(fh)
    except (OSError, ValueError):
        pass
    progs = derive(model_cls, traced)
    progs["key"] = key
    write_atomic(path, json.dumps(progs))
    return progs


def derive(model_cls, traced: dict) -> dict:
    """Each part's program as written, and the exact derivatives of the smooth ones."""
    import sympy as sp
    n, m, k = len(model_cls.states), len(model_cls.inputs), len(model_cls.parameters)
    syms = {c: [sp.Symbol(f"{c}{i}", real=True) for i in range(size)]
            for c, size in (("x", n), ("u", m), ("p", k), ("xp", n))}
    out = {}
    for part, (prog, outs) in traced.items():
        lines, exprs = emit(prog, outs, _ref)
        out[part] = {"lines": lines, "out": exprs}
        if not PARTS[part][1]:
            continue
        vals = [sp.sympify(v) for v in replay(prog, outs, syms, sp)]
        wrt = syms["x"] + (syms["u"] if part == "dynamics" else [])
        out[part + "_jacobian"] = _matrix_program([[sp.diff(v, w) for w in wrt] for v in vals])
    return out


def _matrix_program(M) -> dict:
    """A matrix of sympy expressions as lines (common subexpressions hoisted) and its entries
    (None where the entry is zero)."""
    import sympy as sp
    flat = [e for row in M for e in row]
    idx = [i for i, e in enumerate(flat) if e != 0]
    subs, red = sp.cse([flat[i] for i in idx], symbols=sp.numbered_symbols("c"), optimizations="basic")
    pr = _printer()
    text = lambda e: pr.doprint(e).replace("numpy.", "np.")   # noqa: E731
    lines = [f"{s} = {text(e)}" for s, e in subs]
    entries = [None] * len(flat)
    for i, e in zip(idx, red):
        entries[i] = text(e)
    cols = len(M[0]) if M else 0
    return {"lines": lines, "out": [entries[r * cols:(r + 1) * cols] for r in range(len(M))]}


def _printer():
    """sympy's numpy printer, with every number printed as the double it stands for (repr)."""
    from sympy.printing.numpy import NumPyPrinter

    class Printer(NumPyPrinter):
        def _print_Float(self, e):
            return repr(float(e))

        def _print_Rational(self, e):
            return repr(float(e)) if e.q != 1 else repr(float(e.p))

    return Printer({"fully_qualified_modules": True})


def inputs_used(texts) -> list[str]:
    """The input names (x3, u0, p1, xp2) that program text uses, sorted by kind and index."""
    found = set()
    for t in texts:
        found.update(re.findall(r"\b((?:xp|x|u|p)\d+)\b", t or ""))
    order = {"x": 0, "u": 1, "p": 2, "xp": 3}
    return sorted(found, key=lambda s: (order[re.match(r"[a-z]+", s).group()], int(re.search(r"\d+", s).group())))
