"""The ``sos`` verifier: sums-of-squares conditions on a Taylor-polynomial model of the closed loop.

This is the certificate of Tedrake et al. (2010, "LQR-trees") and of Drake's MATLAB
``sampledFiniteTimeVerification`` (Tobenkin, Manchester & Tedrake, "Invariant funnels around
trajectories using sum-of-squares programming"), imposed at sampled times of a branch.

Model
-----
At a time t_k the closed loop error dynamics zdot = f(x0 + z, sat(u0 - K z)) - xd0 is replaced,
region by region of the input saturation, by its degree-``sos.taylor_degree`` Taylor polynomial
in z (exact derivatives of ``sys.f_symbolic`` by pydrake.symbolic; a system without
``f_symbolic`` gets derivatives by central differences of its analytic Jacobians).  Every
program is written in whitened coordinates z = L^-T w (S = L L'), so that V = w'w and the level
sets of V are spheres; this keeps the SDPs well conditioned whatever the shape of S.

Input saturation (Tedrake 2010)
-------------------------------
The state space is split, input by input, into the unsaturated slab
u_min <= u0 - K z <= u_max and the two saturated half-spaces, each with its own (exact) Taylor
model: in a saturated region the input is the constant limit, so the model is the Taylor
polynomial of f(x0 + z, u_lim).  Each region's condition carries S-procedure multipliers
(SOS polynomials) on the linear inequalities that define it.  Regions that do not meet the set
being certified are dropped, so a funnel that never saturates costs one SOS constraint.
(Option ``sos.saturation="slab"`` instead restricts rho so that the set stays inside the
unsaturated slab; for the goal it is also the automatic fall-back when the region program fails
numerically.)

Goal (fixed point): Drake's ``RegionOfAttraction`` formulation, one SDP:
    maximise rho  s.t.  V^d (V - rho) + lambda_r Vdot_r - sum_j sigma_rj g_rj  is SOS  per region r,
with lambda_r free, sigma_rj SOS and g_rj >= 0 describing region r; it proves
Vdot = 0 (and z != 0) => V >= rho, hence Vdot < 0 on {0 < V < rho} (Vdot is negative definite at
the origin and continuous across the regions).

Branch (funnel): rho is certified at the sampled times t_k (every ``sos.time_stride``-th grid
point and the last one) and interpolated in between: by default exponentially (linear in log rho,
rhodot = c rho with c = ln(rho_k+1 / rho_k) / h), or linearly (``sos.interpolation="linear"``,
rhodot = (rho_k+1 - rho_k) / h).  On every interval the condition Vdot <= rhodot on the boundary
V = rho is imposed at both ends.  For a level rho at t_k one SDP gives an upper bound on the
largest Vdot on the boundary (the S-procedure multiplier lambda is free: the boundary is an
equality):
    minimise gamma  s.t.  gamma - Vdot_r + lambda_r (V - rho) - sum_j sigma_rj g_rj  is SOS  per r.
rho is found backwards in time, interval by interval: the far end caps rho_k (for exponential
interpolation rho_k <= rho_k+1 exp(-h gamma_k+1 / rho_k+1), which is always positive: a funnel
that must shrink fast backwards in time, as along saturated arcs, is never infeasible for it,
whereas a linear rho cannot shrink faster than by h rhodot), and the near-end condition is
solved for the largest rho_k by fixed-point steps and a bracketed (Illinois regula-falsi)
search in log rho; every accepted level is certified by a successful program.  An interval that
cannot be certified is split (down to single grid steps).  The nominal's defect
e = f(x0, u0) - xd0 at the grid points between the sampled times (the cubic interpolant is only
consistent with the dynamics at the collocation knots and midpoints) is bounded analytically,
|2 z'S e| <= 2 sqrt(rho) sqrt(e'Se), and added to the conditions of its interval
(``sos.defect_margin``); without it, thin funnels are not sound between the sampled times.
Only numbers change inside the search: the polynomial structure is built once per sampled time,
with numpy, and handed to MathematicalProgram as one linear equality constraint and a few PSD
Gram matrices.

Robustness: no initial rho has to be supplied: the search starts at the cap and shrinks;
a program that fails numerically counts as "not certified" (after trying the fall-back solver)
and shrinks the level; when nothing positive can be certified :class:`SosFailure` is raised with
the reason, which the planner counts as a failed branch.

The model is a Taylor polynomial, so - as in the papers - the certificate is exact for the model
and approximate for the true dynamics; funnels are also certified only at the sampled times.
"""
from .funnel import sos_certificate, sos_rho
from .goal import sos_goal_rho
from .jump import sos_jump_bound, sos_jump_ok
from .sdp import SosFailure
from .taylor import taylor_closed_loop

__all__ = ["SosFailure", "sos_certificate", "sos_rho", "sos_goal_rho", "sos_jump_bound", "sos_jump_ok",
           "taylor_closed_loop"]
