"""``lqrtree evaluate``: run the tree's policy from many states and measure what it promises.

Success (fixed point): the rollout is inside the goal's region of attraction during the whole
last ``settle_s`` seconds of the horizon.  Success (limit cycle): at least ``min_steps`` impacts
without a fall and inside the cycle's funnel at the end.  ``in_funnel_success_fraction`` is the
success rate over the states that the tree claims (tree.contains), the soundness figure of the
certificates; ``root_only_success_fraction`` runs the goal controller alone from the same states, and
``goal_funnel_fraction`` is the share of them inside the goal's own certified funnel.

With ``inside=True`` the states are drawn inside the funnels instead (a funnel slice chosen
uniformly over the tree's knots, then uniformly in its ellipsoid, kept where the tree claims
the state, see :func:`funnel_states`): a region draw puts few states
in thin funnels (a walker's tree holds well under 1 % of its region), too few to measure
soundness, which this draw measures on as many states as asked for.
"""
from __future__ import annotations

import time

import numpy as np

from .closedloop.simulation import simulate
from .funnels.geometry import ellipsoid_samples
from .policy import BatchPolicy, entry_default
from .progress import counter
from .tree import Tree


def json_safe(obj):
    """NaN (e.g. an in-funnel success rate over no in-funnel states) is not JSON: null instead."""
    if isinstance(obj, float) and obj != obj:
        return None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def success(tree: Tree, roll, sigma: float = 0.0):
    """Per rollout: SPEC §3's success towards the tree's goal (:meth:`lqrtree.goal.Goal.success`)."""
    return tree.goal.success(tree.system, roll, sigma)


def rollouts(tree: Tree, X0: np.ndarray, *, root_only: bool = False, sigma: float = 0.0,
             seed: int = 0, duration: float | None = None, dt: float | None = None,
             entry: bool | None = None):
    pol = BatchPolicy(tree, root_only=root_only, entry=entry)
    pol.reset(len(X0))
    duration = tree.horizon() if duration is None else duration
    dt = tree.system.control_dt if dt is None else dt
    return simulate(tree.system, pol, X0, duration, dt, sigma=sigma, rng=np.random.default_rng([seed, 7]))


def entry_rule(tree: Tree, entry: bool | None = None) -> str:
    """How the policy picks the funnel of a state that no funnel holds (reported by evaluate)."""
    return "by simulation (lqrtree.policy.entry)" if entry_default(tree.system, entry=entry) else "least V/rho"


def funnel_states(tree: Tree, rng: np.random.Generator, k: int) -> np.ndarray:
    """k states drawn inside the tree's funnels: a knot uniformly among those with a funnel (goal
    included), then a point uniformly in that knot's ellipsoid, kept if the tree claims it
    (``tree.contains``): draws that cannot physically occur (a walker's foot below the ground:
    the ellipsoids of a pre-impact piece reach across the guard) and, on falsified trees, draws
    outside the sampling region (where their funnels were never tested) are drawn again."""
    fl = tree.flat()
    rows = np.nonzero(fl.rho > 0)[0]
    if len(rows) == 0:
        raise ValueError("the tree has no funnel to draw states from")
    out, tries = [], 0
    while len(out) < k:
        tries += k
        if tries > 1000 * k:
            raise ValueError("the tree claims almost none of its funnels' states")
        for r in rows[rng.integers(len(rows), size=k - len(out))]:
            x = fl.x0[r] + ellipsoid_samples(fl.form[r], fl.rho[r], 1, rng)[0]
            if tree.contains(x):
                out.append(x)
    return np.array(out)


def region_states(system, samples: int, seed: int) -> np.ndarray:
    """The states ``lqrtree evaluate --samples N --seed S`` draws from the evaluation region: a
    stream of their own (with default_rng(seed) a build and an evaluation of the same seed would
    draw the same states, and the evaluation would test the build's own samples)."""
    return system.sample_states(system.eval_region, np.random.default_rng([seed, 0xE7A1]), samples)


def evaluate(tree: Tree, samples: int, seed: int, sigma: float = 0.0, batch: int = 250,
             progress: bool = False, inside: bool = False, entry: bool | None = None) -> dict:
    """The report of SPEC §3 ``evaluate`` (``inside``: states drawn inside the funnels;
    ``entry``: as :meth:`Tree.controller`)."""
    t0 = time.perf_counter()
    sys = tree.system
    if inside:
        X0 = funnel_states(tree, np.random.default_rng([seed, 0xE7A1]), samples)
        held = np.ones(samples, dtype=bool)          # funnel_states keeps only claimed states
    else:
        X0 = region_states(sys, samples, seed)
        held = np.array([tree.contains(x) for x in X0], dtype=bool)
    # the goal's own certified funnel (the set branches end in: a cycle's basin, a fixed point's
    # region of attraction), among the admissible states
    in_goal = tree.goal.holds(sys, X0, "basin") & sys.admissible(X0) if samples else np.zeros(0, bool)
    ok = np.zeros(samples, dtype=bool)
    ok_root = np.zeros(samples, dtype=bool)
    bar = counter(2 * samples, "evaluate", disable=not progress)
    for a in range(0, samples, batch):
        sl = slice(a, a + batch)
        ok[sl] = success(tree, rollouts(tree, X0[sl], sigma=sigma, seed=seed + a, entry=entry), sigma)
        bar.update(len(X0[sl]))
        ok_root[sl] = success(tree, rollouts(tree, X0[sl], root_only=True, sigma=sigma, seed=seed + a), sigma)
        bar.update(len(X0[sl]))
    bar.close()
    return {
        "system": sys.name,
        "draw": "funnels" if inside else "region",
        "samples": int(samples),
        "seed": int(seed),
        "noise_sigma": float(sigma),
        "success_test": tree.goal.success_test(sys, sigma),
        "entry": entry_rule(tree, entry),
        "success_fraction": float(ok.mean()) if samples else float("nan"),
        "in_funnel_fraction": float(held.mean()) if samples else float("nan"),
        "in_funnel_success_fraction": float(ok[held].mean()) if held.any() else float("nan"),
        "root_only_success_fraction": float(ok_root.mean()) if samples else float("nan"),
        "goal_funnel_fraction": float(in_goal.mean()) if samples else float("nan"),
        "in_funnel_samples": int(held.sum()),
        "wall_time_s": time.perf_counter() - t0,
    }
