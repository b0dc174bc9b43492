"""Compiled (numba) kernels, one module per concept they speed up:

* ``core``: numba itself, the kernel templates (instantiated per model) and the first of them:
  one state's RK4 step, the batch RK4 step under every rollout, f with its Jacobians and the
  reset with its Jacobian (collocation's constraints);
* ``generate``: each model's compiled module, generated from its definition
  (:class:`lqrtree.systems.Model`): the model's functions one state at a time (``model`` names
  them) and the templates on them;
* ``policy``: the tracking law's implementation (its numpy oracle:
  :class:`lqrtree.closedloop.Tracker`): the look-up of one state and the law of one loop at one
  sample, which the single-loop policy, the batched call and every compiled rollout run;
* ``rollout``: a walker's closed loops under the tree's tracking, impacts included, as
  ``simulate`` runs them with a :class:`lqrtree.closedloop.Tracker` that does not
  look up again (the verifiers' impact checks, entry by simulation's test rollouts);
* ``collocation``: the Hermite-Simpson defects of a collocation segment with their Jacobian;
* ``riccati``: TVLQR's Riccati sweep;
* ``verifier``: the sampling verifier's level search;
* ``sets``: the scan of the limit cycle's sets over its times (:meth:`lqrtree.goal.CycleGoal.holds`).

For the few states of a strike search, a verifier's rollout or a single loop, numpy's per-call
overhead is nearly all of the time.  The kernels do one state at a time in the same arithmetic,
in the same order, as the numpy code they stand for (``tests/closedloop/test_kernels.py`` and
``tests/policy/test_policy.py`` hold them to it).

numba is a dependency (pyproject.toml); where it cannot be imported, or ``LQRTREE_NUMBA=0``, or
the system is not a model defined through :class:`lqrtree.systems.Model` (or a subclass replaced a
derived method), the factories (``rk4_kernel``, ``sampling_kernel``, ...) return None and the
numpy path runs.  Compiled once per machine (``cache=True``, numba's cache beside these files and
beside each generated module), so build workers do not each pay the compilation.
"""
from .collocation import hermite_simpson_defects, hermite_simpson_midpoints
from .core import available
from .generate import jacobians_kernel, model_kernels, reset_kernel, rk4_kernel
from .policy import TrackingArrays, batch_law, control_one, lookup_kernel
from .riccati import riccati_sweep
from .rollout import walker_rollout_kernel, walker_seen_kernel
from .verifier import sampling_kernel

__all__ = ["available", "model_kernels", "TrackingArrays", "batch_law", "rk4_kernel", "jacobians_kernel", "reset_kernel", "control_one", "lookup_kernel",
           "hermite_simpson_defects", "hermite_simpson_midpoints", "riccati_sweep", "sampling_kernel",
           "walker_rollout_kernel", "walker_seen_kernel"]
