"""A model's definition recorded as a straight-line program, operation by operation, as written.

A definition (:class:`lqrtree.systems.Model`) is plain numeric Python: ``+ - * / **``, ``abs``,
comparisons, ``& | ~`` and numpy's functions (``np.sin``, ``np.cos``, ...).  Called once with
:class:`Var` arguments it records each operation in the order Python evaluates it, without any
algebra (no reordering, no folding): printed back (:func:`emit`), the program computes exactly the
floating-point numbers that the definition computes on floats, in numpy (vectorised) and in numba
(one state).  The same program is replayed onto sympy (:func:`replay`) for exact derivatives and
onto pydrake.symbolic for the SoS verifier's polynomial models.
"""
from __future__ import annotations

import math

import numpy as np

#: numpy functions a definition may use (one argument), and their names in the printed code
UNARY = {np.sin: "sin", np.cos: "cos", np.tan: "tan", np.exp: "exp", np.log: "log",
         np.sqrt: "sqrt", np.tanh: "tanh", np.sinh: "sinh", np.cosh: "cosh", np.arctan: "arctan",
         np.arcsin: "arcsin", np.arccos: "arccos", np.absolute: "abs", np.negative: "neg",
         np.square: "square", np.logical_not: "not"}
BINARY = {np.add: "add", np.subtract: "sub", np.multiply: "mul", np.true_divide: "div",
          np.power: "pow", np.arctan2: "arctan2", np.less: "lt", np.less_equal: "le",
          np.greater: "gt", np.greater_equal: "ge", np.logical_and: "and", np.logical_or: "or"}
#: the operations that are not smooth (no derivative is taken through them)
LOGICAL = {"lt", "le", "gt", "ge", "and", "or", "not"}
_INFIX = {"add": "+", "sub": "-", "mul": "*", "div": "/", "pow": "**", "lt": "<", "le": "<=",
          "gt": ">", "ge": ">="}


class Program:
    """Nodes ``(op, args)``: ``("in", (kind, i))`` for an input (kind "x", "u", "p" or "xp": the
    previous sample of a state stream), ``("const", (value,))`` and operations on earlier nodes."""

    def __init__(self):
        self.nodes: list[tuple[str, tuple]] = []

    def add(self, op: str, args: tuple) -> "Var":
        self.nodes.append((op, args))
        return Var(self, len(self.nodes) - 1)

    def inputs(self, kind: str, k: int) -> list["Var"]:
        return [self.add("in", (kind, i)) for i in range(k)]

    def node(self, v) -> int:
        """The node of a Var of this program, or a new constant node for a number."""
        if isinstance(v, Var):
            if v.prog is not self:
                raise ValueError("a definition mixed values of two traces")
            return v.i
        if isinstance(v, (bool, np.bool_)):
            return self.add("const", (bool(v),)).i
        if isinstance(v, (int, float, np.integer, np.floating)) and math.isfinite(float(v)):
            return self.add("const", (int(v) if isinstance(v, (int, np.integer)) else float(v),)).i
        raise TypeError(f"a definition may compute with numbers and its arguments only, got {v!r}")

    def outputs(self, values) -> list[int]:
        return [self.node(v) for v in values]

    def text(self, outs: list[int]) -> str:
        """A canonical text of the program that computes ``outs`` (what the cache is keyed by)."""
        return ";".join(f"{op}{args}" for op, args in self.nodes) + "->" + repr(outs)


class Var:
    """A value of a definition being traced: every operation on it is a node of its program."""

    __slots__ = ("prog", "i")
    __array_priority__ = 1000

    def __init__(self, prog: Program, i: int):
        self.prog, self.i = prog, i

    def _op(self, op, *args):
        return self.prog.add(op, tuple(self.prog.node(a) for a in args))

    def __add__(self, o): return self._op("add", self, o)
    def __radd__(self, o): return self._op("add", o, self)
    def __sub__(self, o): return self._op("sub", self, o)
    def __rsub__(self, o): return self._op("sub", o, self)
    def __mul__(self, o): return self._op("mul", self, o)
    def __rmul__(self, o): return self._op("mul", o, self)
    def __truediv__(self, o): return self._op("div", self, o)
    def __rtruediv__(self, o): return self._op("div", o, self)
    def __pow__(self, o): return self._op("pow", self, o)
    def __rpow__(self, o): return self._op("pow", o, self)
    def __neg__(self): return self._op("neg", self)
    def __pos__(self): return self
    def __abs__(self): return self._op("abs", self)
    def __lt__(self, o): return self._op("lt", self, o)
    def __le__(self, o): return self._op("le", self, o)
    def __gt__(self, o): return self._op("gt", self, o)
    def __ge__(self, o): return self._op("ge", self, o)
    def __and__(self, o): return self._op("and", self, o)
    def __rand__(self, o): return self._op("and", o, self)
    def __or__(self, o): return self._op("or", self, o)
    def __ror__(self, o): return self._op("or", o, self)
    def __invert__(self): return self._op("not", self)

    def __bool__(self):
        raise TypeError("a definition cannot branch on its state (if/while/and/or): write the "
                        "choice with & | ~ and np.where-free arithmetic")

    def __array_ufunc__(self, ufunc, method, *args, **kw):
        if method != "__call__" or kw:
            return NotImplemented
        if len(args) == 1 and ufunc in UNARY:
            return self._op(UNARY[ufunc], *args)
        if len(args) == 2 and ufunc in BINARY:
            return self._op(BINARY[ufunc], *args)
        return NotImplemented


def live(prog: Program, outs: list[int]) -> list[int]:
    """The nodes that the outputs depend on, in program order (dead code left out)."""
    need = set(outs)
    for i in range(len(prog.nodes) - 1, -1, -1):
        if i in need and prog.nodes[i][0] not in ("in", "const"):
            need.update(prog.nodes[i][1])
    return sorted(need)


def emit(prog: Program, outs: list[int], ref) -> tuple[list[str], list[str]]:
    """Python lines that compute the outputs, one operation a line in program order, and the
    outputs' expressions.  ``ref(kind, i)`` is the text of an input (``x[..., 0]``, ``p[2]``)."""
    lines, name = [], {}
    for i in live(prog, outs):
        op, a = prog.nodes[i]
        if op == "in":
            name[i] = ref(*a)
            continue
        if op == "const":
            name[i] = repr(a[0])
            continue
        args = [name[j] for j in a]
        if op in _INFIX:
            expr = f"{args[0]} {_INFIX[op]} {args[1]}"
        elif op == "neg":
            expr = f"-{args[0]}"
        elif op in ("and", "or", "not"):
            expr = f"np.logical_{op}({', '.join(args)})"
        else:
            expr = f"np.{'absolute' if op == 'abs' else op}({', '.join(args)})"
        name[i] = f"t{i}"
        lines.append(f"t{i} = {expr}")
    return lines, [name[j] for j in outs]


def replay(prog: Program, outs: list[int], inputs: dict, lib) -> list:
    """The outputs computed on other values: ``inputs[kind]`` the values of each kind of input,
    ``lib`` a module with sin, cos, ... (sympy, pydrake.symbolic; abs is Python's)."""
    val = {}
    for i in live(prog, outs):
        op, a = prog.nodes[i]
        if op == "in":
            val[i] = inputs[a[0]][a[1]]
            continue
        if op == "const":
            val[i] = a[0]
            continue
        v = [val[j] for j in a]
        if op in LOGICAL:
            raise ValueError("a comparison has no derivative")
        val[i] = {"add": lambda: v[0] + v[1], "sub": lambda: v[0] - v[1], "mul": lambda: v[0] * v[1],
                  "div": lambda: v[0] / v[1], "pow": lambda: v[0] ** v[1], "neg": lambda: -v[0],
                  "abs": lambda: abs(v[0]), "square": lambda: v[0] * v[0],
                  "arctan2": lambda: _fn(lib, "atan2")(v[0], v[1])}.get(op, lambda: None)()
        if val[i] is None:
            val[i] = _fn(lib, {"arctan": "atan", "arcsin": "asin", "arccos": "acos"}.get(op, op))(v[0])
    return [val[j] for j in outs]


def _fn(lib, name):
    return getattr(lib, name)
