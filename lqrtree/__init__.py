"""lqrtree: feedback motion planning with LQR-trees, for fixed points and hybrid limit cycles.

    import lqrtree
    tree = lqrtree.load("DIR/tree.npz")   # or a directory holding tree.npz
    ctrl = tree.controller(); ctrl.reset(); u = ctrl(t, x)
"""
__version__ = "0.1.0"


def load(path):
    """Load a tree file written by ``lqrtree build`` or ``Tree.save`` (see :func:`lqrtree.tree.load`)."""
    from .tree import load as _load
    return _load(path)


def __getattr__(name):
    # heavy modules (pydrake, scipy) load on first use, so `lqrtree --help` stays quick
    if name in ("Tree", "TreeFileError"):
        from . import tree
        return getattr(tree, name)
    if name in ("build", "BuildOptions"):
        from . import planner
        return getattr(planner, name)
    if name == "get_system":
        from .systems import get_system
        return get_system
    raise AttributeError(f"module 'lqrtree' has no attribute {name!r}")
