"""The same seeds give the same trees as the code before the layout move (issue 21) and before the
walker's variants retired (issue 31): digests of the tree files that 90638c0 (fixed points,
the walker's sampling tree) and fbf3f5f (the walker's simulation and fitted trees) built, seed by
seed, kept beside this file in reference_trees.json."""
import json
import os

import numpy as np
import pytest

from lqrtree.planner import build_options
from lqrtree.planner import build
from lqrtree.systems import get_system

REFERENCE = os.path.join(os.path.dirname(__file__), "reference_trees.json")


def digest(path: str) -> dict:
    """Per array of a tree file: integer arrays whole; float arrays as 32 block sums of their rows
    projected on a fixed random direction, with the sum of their magnitudes as the scale."""
    out = {}
    rng = np.random.default_rng(0)
    with np.load(path, allow_pickle=False) as z:
        for k in sorted(z.files):
            if k == "metadata":
                continue
            a = z[k]
            if np.issubdtype(a.dtype, np.integer):
                out[k] = {"shape": list(a.shape), "values": a.ravel().tolist()}
            else:
                flat = a.reshape(len(a), -1) if a.ndim > 1 else a[:, None]
                d = flat @ rng.standard_normal(flat.shape[1])
                out[k] = {"shape": list(a.shape), "blocks": [float(b.sum()) for b in np.array_split(d, 32)],
                          "scale": float(np.abs(flat).sum())}
    return out


def assert_same(got: dict, want: dict) -> None:
    assert sorted(got) == sorted(want)
    for k, w in want.items():
        g = got[k]
        assert g["shape"] == w["shape"], k
        if "values" in w:
            assert g["values"] == w["values"], k
        else:
            tol = 1e-10 * max(w["scale"], 1.0)
            np.testing.assert_allclose(g["blocks"], w["blocks"], rtol=0, atol=tol, err_msg=k)


@pytest.fixture(scope="module")
def reference():
    with open(REFERENCE) as fh:
        return json.load(fh)


@pytest.mark.parametrize("name, kw", [("pendulum", dict(max_iter=40, seed=3)),
                                      ("cart-pole", dict(max_iter=60, seed=2))])
def test_fixed_point_trees_are_the_ones_before_the_move(name, kw, reference, tmp_path):
    sys_ = get_system(name)
    tree, _ = build(sys_, build_options(sys_, **kw))
    tree.save(tmp_path / "tree.npz")
    assert_same(digest(str(tmp_path / "tree.npz")), reference[name])


@pytest.mark.parametrize("name, verifier, funnels", [("sampling", "sampling", None),
                                                     ("simulation-riccati", "simulation", "riccati"),
                                                     ("fitted", "simulation", "fitted")])
def test_walker_trees_are_the_ones_before_the_move(name, verifier, funnels, walker_goal, reference, tmp_path):
    """The S-shaped funnels by the sampling and simulation verifiers, and fitted branch funnels
    (the walker's default, on the clock's goal): the trees fbf3f5f built, before the variants
    retired (issue 31)."""
    w = get_system("compass-gait")
    opts = build_options(w, verifier=verifier, funnels=funnels, max_iter=12, max_samples=30, seed=1)
    tree, _ = build(w, opts, goal=walker_goal)
    tree.save(tmp_path / "tree.npz")
    assert_same(digest(str(tmp_path / "tree.npz")), reference[f"compass-gait-{name}"])
