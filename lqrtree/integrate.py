"""The classical fourth-order Runge–Kutta step, written once for every integrator in the package
(closed-loop rollouts, the planner's consistent nominal, the Riccati and covariance sweeps)."""
from __future__ import annotations


def rk4_step(f, x, h):
    """x after one classical RK4 step of length h of x' = f(x, s), where s is the stage's place in
    the step as a fraction of it (0, 1/2, 1/2, 1): callers interpolate whatever changes along the
    step (gains, nominals, Jacobians) by it, or ignore it.  A negative h steps backwards in time
    (the Riccati sweeps).  x may be an array of any shape that f keeps; h a scalar or an array
    that broadcasts against x."""
    k1 = f(x, 0.0)
    k2 = f(x + 0.5 * h * k1, 0.5)
    k3 = f(x + 0.5 * h * k2, 0.5)
    k4 = f(x + h * k3, 1.0)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
