"""The public way to add a system: describe it once, as a :class:`Model`; lqrtree derives the rest.

A model is a class with its data (states, inputs, parameters with their defaults, input limits,
wrapped angles, goal, weights, region) and its definitions, plain numeric Python (``+ - * / **``,
``abs``, comparisons, ``& | ~``, numpy's ``np.sin``, ``np.cos``, ...) that read the parameters as
``self.<name>``:

==========================  ================================  ==============================
definition                  returns                           derived (vectorised numpy)
==========================  ================================  ==============================
``dynamics(self, x, u)``    the n state derivatives           ``f``, ``jacobians``, ``f_symbolic``
``impact_guard(self, x)``   one number, > 0 before a strike   ``guard``, ``guard_gradient``
``impact_reset(self, x)``   the n states after it             ``reset``, ``reset_jacobian``
``impact_active(self, x)``  whether a zero is a real strike   ``guard_active``
``fall(self, x)``           whether the state is a fall       ``fallen``
``impact_seen(self, xp, x)``  a strike between two samples    ``impact_detected``
==========================  ================================  ==============================

Only ``dynamics`` is needed; a model with ``impact_guard`` and ``impact_reset`` is hybrid.  Each
definition is recorded once per class (:mod:`.trace`); the derived functions compute the
definition's own arithmetic, the Jacobians are sympy's exact derivatives (:mod:`.derive`), the
compiled kernels (:mod:`lqrtree.kernels.generate`) are printed from the same programs, and the SoS
verifier's polynomial model is the definition replayed on pydrake.symbolic.  docs/systems.md shows
a whole model (the acrobot) and the steps to register one.
"""
from __future__ import annotations

import numpy as np

from . import derive
from .base import Box, System
from .trace import replay

#: the derived methods, the part each comes from, and its arguments
_METHODS = {"f": ("dynamics", "x, u"), "jacobians": ("dynamics_jacobian", "x, u"),
            "guard": ("impact_guard", "x"), "guard_gradient": ("impact_guard_jacobian", "x"),
            "reset": ("impact_reset", "x"), "reset_jacobian": ("impact_reset_jacobian", "x"),
            "guard_active": ("impact_active", "x"), "fallen": ("fall", "x"),
            "impact_detected": ("impact_seen", "x_prev, x")}


class Model(System):
    """A system described once.  Subclasses set the class attributes below and define
    ``dynamics`` (and, for a hybrid system, ``impact_guard`` and ``impact_reset``); the constructor
    takes every parameter by name (its default from :attr:`parameters`) and ``Q``, ``R``,
    ``sample_region``, ``eval_region``, and a tree file stores them all (:meth:`System.params`)."""

    #: state and input names (their number is n and m)
    states: tuple[str, ...] = ()
    inputs: tuple[str, ...] = ()
    #: the states that are angles wrapped to [-pi, pi)
    wrapped: tuple[str, ...] = ()
    #: the physical constants and limits, name -> default (the constructor's arguments)
    parameters: dict = {}
    #: per input, the parameter that bounds it: u_i in [-p, p]
    input_limits: tuple[str, ...] = ()
    #: parameters that may be zero, and parameters of either sign (the rest must be positive)
    nonnegative: tuple[str, ...] = ()
    signed: tuple[str, ...] = ()

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        cls.n, cls.m = len(cls.states), len(cls.inputs)
        cls.state_names, cls.input_names = tuple(cls.states), tuple(cls.inputs)
        cls.param_names = tuple(cls.parameters) + ("Q", "R", "sample_region", "eval_region")
        cls.hybrid = callable(getattr(cls, "impact_guard", None)) and callable(getattr(cls, "impact_reset", None))
        if any(p in vars(cls) for p in derive.PARTS):
            cls._compiled_for = None            # this class defines the model: compile it on first use

    def __init__(self, *args, Q=None, R=None, sample_region: Box | None = None,
                 eval_region: Box | None = None, **params):
        cls = type(self)
        if len(args) > len(cls.parameters):
            raise TypeError(f"{cls.__name__} takes at most {len(cls.parameters)} positional parameters")
        for k, v in zip(cls.parameters, args):
            if k in params:
                raise TypeError(f"{cls.__name__} got {k} twice")
            params[k] = v
        unknown = sorted(set(params) - set(cls.parameters))
        if unknown:
            raise TypeError(f"{cls.__name__} has no parameter(s) {', '.join(unknown)}")
        for k, default in cls.parameters.items():
            setattr(self, k, float(params.get(k, default)))
        self._p = tuple(getattr(self, k) for k in cls.parameters)
        self.wrap_mask = np.array([s in cls.wrapped for s in cls.states], dtype=bool)
        lim = np.array([getattr(self, k) for k in cls.input_limits], dtype=float)
        self.u_min, self.u_max = -lim, lim
        self.Q = np.array(cls.Q if Q is None else Q, dtype=float)
        self.R = np.array(cls.R if R is None else R, dtype=float).reshape(cls.m, cls.m)
        self.sample_region = cls.sample_region if sample_region is None else sample_region
        self.eval_region = self.sample_region if eval_region is None else eval_region
        self.x_goal = None if cls.x_goal is None else np.array(cls.x_goal, dtype=float)
        self.u_goal = None if cls.u_goal is None else np.array(cls.u_goal, dtype=float)
        free = set(cls.nonnegative) | set(cls.signed)
        self._check(**{k: getattr(self, k) for k in cls.parameters if k not in free})
        for k in cls.nonnegative:
            v = getattr(self, k)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{k} must be a non-negative number, got {v!r}")
        for k in cls.signed:
            if not np.isfinite(getattr(self, k)):
                raise ValueError(f"{k} must be a finite number, got {getattr(self, k)!r}")
        self.check()
        _compile(_owner(cls))

    def __setstate__(self, state: dict) -> None:
        # an unpickled model (a build worker's) is made without __init__: its class's derived
        # methods must be installed in this process too
        _compile(_owner(type(self)))
        self.__dict__.update(state)

    def check(self) -> None:
        """Further checks of the parameters (a one-line ValueError); none by default."""

    @property
    def parameter_vector(self) -> np.ndarray:
        """The parameters in :attr:`parameters`' order (the compiled kernels' ``p``)."""
        return np.array(self._p, dtype=float)

    @classmethod
    def programs(cls) -> dict:
        """The straight-line programs derived from the definition (:func:`derive.programs`)."""
        return _compile(_owner(cls))["programs"]

    @classmethod
    def derived(cls, *names: str) -> bool:
        """Whether each named method (``f``, ``reset``, ...) is still the one derived from the
        definition (a subclass may replace one by its own: then no kernel stands for it)."""
        owner = _owner(cls)
        made = _compile(owner)["methods"]
        return all(n in made and getattr(cls, n) is made[n] for n in names)

    def f_symbolic(self, x, u):
        """f on pydrake.symbolic variables (the SoS verifier's exact Taylor models): the
        definition replayed with this model's parameter values."""
        import pydrake.symbolic as sym
        prog, outs = _compile(_owner(type(self)))["traced"]["dynamics"]
        return np.array(replay(prog, outs, {"x": list(x), "u": list(u), "p": list(self._p)}, sym),
                        dtype=object)


def _owner(cls) -> type:
    """The class whose definitions a model class uses (the nearest that defines one)."""
    for c in cls.__mro__:
        if "_compiled_for" in vars(c):
            return c
    raise TypeError(f"{cls.__name__} defines no dynamics")


def _compile(owner) -> dict:
    """Derive the owner's programs and install its vectorised numpy methods (once per class)."""
    done = vars(owner).get("_compiled")
    if done is not None:
        return done
    traced = derive.traced_programs(owner)
    progs = derive.programs(owner, traced)
    methods = {}
    for name, (part, args) in _METHODS.items():
        if part in progs and name not in vars(owner):
            methods[name] = _numpy_method(name, args, progs[part], owner.n, owner.m)
            setattr(owner, name, methods[name])
    owner._compiled = {"programs": progs, "traced": traced[0], "methods": methods}
    return owner._compiled


def _numpy_method(name: str, args: str, prog: dict, n: int, m: int):
    """One derived method as vectorised numpy source, made by exec."""
    out = prog["out"]
    flat = [e for row in out for e in row] if out and isinstance(out[0], list) else list(out)
    used = derive.inputs_used(prog["lines"] + flat)
    src = [f"def {name}(self, {args}):"]
    for a in args.split(", "):
        src.append(f"    {a} = np.asarray({a}, dtype=float)")
    src.append("    p = self._p")
    for v in used:
        kind, i = (v[:2], v[2:]) if v.startswith("xp") else (v[0], v[1:])
        src.append(f"    {v} = " + (f"p[{i}]" if kind == "p" else f"{ {'xp': 'x_prev'}.get(kind, kind)}[..., {i}]"))
    src += ["    " + ln for ln in prog["lines"]]
    batch = "np.broadcast_shapes(x.shape[:-1], u.shape[:-1])" if "u" in args else "x.shape[:-1]"
    if name in ("f", "reset"):
        src.append(f"    out = np.empty({batch} + ({n},))")
        src += [f"    out[..., {i}] = {e}" for i, e in enumerate(out)]
        src.append("    return out")
    elif name in ("jacobians", "reset_jacobian", "guard_gradient"):
        src.append(f"    batch = {batch}")
        src.append(f"    A = np.zeros(batch + ({len(out)}, {n}))")
        if name == "jacobians":
            src.append(f"    B = np.zeros(batch + ({n}, {m}))")
        for i, row in enumerate(out):
            for j, e in enumerate(row):
                if e is not None:
                    tgt = f"A[..., {i}, {j}]" if j < n else f"B[..., {i}, {j - n}]"
                    src.append(f"    {tgt} = {e}")
        src.append("    return A, B" if name == "jacobians" else
                   "    return A[..., 0, :]" if name == "guard_gradient" else "    return A")
    else:
        dtype = "float" if name == "guard" else "bool"
        src.append(f"    return np.broadcast_to(np.asarray({out[0]}, dtype={dtype}), {batch}).copy()"
                   if not any(v.startswith("x") for v in used) else f"    return {out[0]}")
    ns = {"np": np}
    exec(compile("\n".join(src) + "\n", f"<{name} derived>", "exec"), ns)
    ns[name].source = "\n".join(src)
    return ns[name]
