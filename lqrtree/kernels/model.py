"""The functions of one model that its generated kernel module defines (:mod:`.generate` prints
them from the model's definition, :mod:`lqrtree.systems.derive`), one state at a time, into
preallocated arrays; ``p`` is the model's parameter vector.  The kernel templates
(:func:`lqrtree.kernels.core.template`) call them by these names; the stubs here only document
them and are never called."""


def f_one(p, x, u, out):
    """out = f(x, u), the definition's own arithmetic."""
    raise NotImplementedError


def jac_one(p, x, u, A, B):
    """A = df/dx, B = df/du at (x, u), every entry written."""
    raise NotImplementedError


def guard_one(p, x):
    """The guard's value (a strike when it falls through zero)."""
    raise NotImplementedError


def guard_rate_one(p, x, xdot):
    """d guard / dt = (d guard / dx) xdot."""
    raise NotImplementedError


def active_one(p, x):
    """Whether a zero of the guard at x is a real strike."""
    raise NotImplementedError


def reset_one(p, x, out):
    """out = the reset (collision) map of x."""
    raise NotImplementedError


def reset_jac_one(p, x, J):
    """J = the reset's Jacobian at x."""
    raise NotImplementedError


def fallen_one(p, x):
    """Whether x is a fall (False for a model without ``fall``)."""
    raise NotImplementedError


def seen_one(p, xp, x):
    """Whether a strike happened between the samples xp and x of a state stream."""
    raise NotImplementedError


#: the names above, which a generated module defines itself
NAMES = ("f_one", "jac_one", "guard_one", "guard_rate_one", "active_one", "reset_one", "reset_jac_one",
         "fallen_one", "seen_one")
