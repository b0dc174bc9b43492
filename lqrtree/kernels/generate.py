"""Each model's compiled kernels, generated from its definition: one Python module per model.

The module holds the model's functions one state at a time (:mod:`.model`'s names, printed from
the straight-line programs that :mod:`lqrtree.systems.derive` makes of the definition, the same
text as the vectorised numpy methods) and a copy of every kernel template
(:func:`.core.template`) that calls them.  It is written into the cache directory
(:func:`lqrtree.systems.derive.cache_dir`) under a name that hashes its whole text and the
sources of the kernels it imports, and imported from there, so that numba's ``cache=True`` keeps
its machine code beside it: a machine compiles each model once (what it costs:
docs/systems.md), and a changed definition, template or kernel is a new file.
"""
from __future__ import annotations

import glob
import hashlib
import importlib.util
import inspect
import os
import re
import sys
import textwrap

import numpy as np

from ..systems import derive
from . import core, model

_LOADED: dict = {}


def model_kernels(system, *methods: str):
    """The generated kernel module of ``system``'s model, or None: numba off, a system that is
    not a :class:`lqrtree.systems.Model`, or one whose ``methods`` (``"f"``, ``"reset"``, ...) are
    not all still the ones derived from its definition (a subclass replaced one)."""
    derived = getattr(type(system), "derived", None)
    if not core.available() or derived is None or not derived(*methods):
        return None
    cls = type(system)
    progs = cls.programs()
    key = (progs["key"], cls.hybrid)
    if key not in _LOADED:
        _LOADED[key] = _load(_source(progs, cls.n, cls.m, cls.hybrid))
    return _LOADED[key]


def _load(text: str):
    """Import (writing it first if new) the module of this text; its name is the hash of the text
    and of the kernels' sources, so models with the same definition share one compiled module."""
    kernels_dir = os.path.dirname(os.path.abspath(__file__))
    h = hashlib.sha256(text.encode())
    for p in sorted(glob.glob(os.path.join(kernels_dir, "*.py"))):
        with open(p, "rb") as fh:
            h.update(fh.read())
    modname = f"lqrtree_kernels_{h.hexdigest()[:20]}"
    path = os.path.join(derive.cache_dir(), modname + ".py")
    if not os.path.exists(path):
        derive.write_atomic(path, text)
    spec = importlib.util.spec_from_file_location(modname, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[modname] = mod
    spec.loader.exec_module(mod)
    return mod


# ---- printing ------------------------------------------------------------------------------
def _bind(prog_texts, indent="    ") -> list[str]:
    """Scalar names of the inputs the program text uses (x0 = x[0], p2 = p[2], xp1 = xp[1])."""
    out = []
    for v in derive.inputs_used(prog_texts):
        kind, i = (v[:2], v[2:]) if v.startswith("xp") else (v[0], v[1:])
        out.append(f"{indent}{v} = {kind}[{i}]")
    return out


def _function(name: str, args: str, prog: dict | None, body, inline: bool = True) -> list[str]:
    """One model function: bind the inputs, the program's lines, then ``body(outputs)``."""
    lines = [f"@jit({'inline=' + repr('always') if inline else ''})", f"def {name}({args}):"]
    if prog is None:
        return lines + ["    " + ln for ln in body(None)]
    flat = [e for row in prog["out"] for e in (row if isinstance(row, list) else [row])]
    lines += _bind(prog["lines"] + flat)
    lines += ["    " + ln for ln in prog["lines"]]
    return lines + ["    " + ln for ln in body(prog["out"])]


def _source(progs: dict, n: int, m: int, hybrid: bool) -> str:
    """The generated module's text."""
    def entries(target, mat, cols, off=0, width=None):
        rows = []
        for i, row in enumerate(mat):
            for j, e in enumerate(row[off:off + (width or cols)]):
                rows.append(f"{target}[{i}, {j}] = {e if e is not None else '0.0'}")
        return rows

    f = progs["dynamics"]
    parts = [_function("f_one", "p, x, u, out", f, lambda o: [f"out[{i}] = {e}" for i, e in enumerate(o)])]
    parts.append(_function("jac_one", "p, x, u, A, B", progs["dynamics_jacobian"],
                           lambda o: entries("A", o, n, 0, n) + entries("B", o, m, n, m)))
    fall = progs.get("fall")
    parts.append(_function("fallen_one", "p, x", fall, lambda o: [f"return {o[0]}" if o else "return False"]))
    if hybrid:
        g, gj = progs["impact_guard"], progs["impact_guard_jacobian"]
        parts.append(_function("guard_one", "p, x", g, lambda o: [f"return {o[0]}"]))
        terms = [("-" if e == "-1" else "+", f"xdot[{j}]" if e in ("1", "-1") else f"({e}) * xdot[{j}]")
                 for j, e in enumerate(gj["out"][0]) if e is not None]
        rate = "0.0" if not terms else ("-" if terms[0][0] == "-" else "") + terms[0][1] + "".join(
            f" {sg} {t}" for sg, t in terms[1:])
        parts.append(_function("guard_rate_one", "p, x, xdot", gj, lambda o: [f"return {rate}"]))
        parts.append(_function("active_one", "p, x", progs.get("impact_active"),
                               lambda o: [f"return {o[0]}" if o else "return True"]))
        r = progs["impact_reset"]
        parts.append(_function("reset_one", "p, x, out", r, lambda o: [f"out[{i}] = {e}" for i, e in enumerate(o)]))
        parts.append(_function("reset_jac_one", "p, x, J", progs["impact_reset_jacobian"],
                               lambda o: entries("J", o, n)))
        parts.append(_function("seen_one", "p, xp, x", progs["impact_seen"], lambda o: [f"return {o[0]}"]))
    head = [f'"""Kernels of the model with programs {progs["key"]}, generated by lqrtree.kernels.generate: '
            'do not edit."""', "import numpy as np", "", "from lqrtree.kernels.core import jit"]
    imports, body = set(), []
    for fn, kw, which in core.TEMPLATES:
        if which == "all" or (which == "hybrid") == hybrid:
            imports |= _imports(fn)
            src = textwrap.dedent(inspect.getsource(fn))
            src = re.sub(r"^@template\(.*?\)\n", f"@jit({', '.join(f'{k}={v!r}' for k, v in kw.items())})\n", src,
                         flags=re.S)
            body.append(src)
    head += sorted(imports)
    return "\n".join(head + [""] + ["\n".join(p) + "\n" for p in parts] + body)


def _imports(fn) -> set[str]:
    """``from module import name`` for the kernels (not the model's) that a template calls."""
    out, g = set(), fn.__globals__
    templates = {t.__name__ for t, _, _ in core.TEMPLATES}
    for name in fn.__code__.co_names:
        v = g.get(name)
        if name in model.NAMES or name in templates or v is None or name == "np":
            continue
        mod = getattr(v, "__module__", None) or getattr(getattr(v, "py_func", None), "__module__", None)
        if mod and mod.startswith("lqrtree.kernels"):
            out.add(f"from {mod} import {name}")
    return out


# ---- the factories of the kernels that are the model alone ------------------------------------
def rk4_kernel(sys):
    """``step(x (B, n), u (B, m), h scalar or (B,)) -> x_next`` compiled for ``sys``, or None."""
    mk = model_kernels(sys, "f")
    if mk is None:
        return None
    p = sys.parameter_vector

    def step(x, u, h):
        x = np.ascontiguousarray(x, dtype=float)
        H = np.full(len(x), h, dtype=float) if np.ndim(h) == 0 else np.ascontiguousarray(h, dtype=float)
        return mk.rk4_batch(p, x, np.ascontiguousarray(u, dtype=float), H)

    return step


def jacobians_kernel(sys):
    """``fj(X (N, n), U (N, m)) -> (F, A, B)``: f and its Jacobians compiled, or None (numba off,
    not a model, or a subclass with its own f or jacobians)."""
    mk = model_kernels(sys, "f", "jacobians")
    if mk is None:
        return None
    p, n, m = sys.parameter_vector, sys.n, sys.m

    def fj(X, U):
        X, U = np.ascontiguousarray(X, float), np.ascontiguousarray(U, float)
        N = len(X)
        F, A, B = np.empty((N, n)), np.empty((N, n, n)), np.empty((N, n, m))
        mk.f_jacobians_batch(p, X, U, F, A, B)
        return F, A, B

    return fj


def reset_kernel(sys):
    """``rj(x (n,)) -> (reset(x), reset_jacobian(x))`` compiled, or None."""
    mk = model_kernels(sys, "reset", "reset_jacobian") if getattr(sys, "hybrid", False) else None
    if mk is None:
        return None
    p, n = sys.parameter_vector, sys.n

    def rj(x):
        out, J = np.empty(n), np.empty((n, n))
        mk.reset_and_jacobian(p, np.ascontiguousarray(x, float), out, J)
        return out, J

    return rj
