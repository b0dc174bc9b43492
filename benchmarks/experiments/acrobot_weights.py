"""The acrobot's LQR weights (docs/systems.md): what the goal's saturated LQR alone brings upright.

    PYTHONPATH=. .venv/bin/python benchmarks/experiments/acrobot_weights.py

For each (Q, R): 6 s rollouts (dt 5 ms) of u = sat(-K wrap(x - x_goal)) from 4000 states of the
region and 4000 of the box +-0.5 rad, +-2 rad/s about upright; the share within 0.01 of upright.
"""
import numpy as np

from lqrtree.closedloop.simulation import simulate
from lqrtree.control import lqr
from lqrtree.systems.acrobot import Acrobot

CASES = [(np.diag([10, 10, 1, 1.0]), r) for r in (1.0, 10.0, 100.0, 0.1)] + [(np.diag([100, 100, 1, 1.0]), 1.0)]

if __name__ == "__main__":
    rng = np.random.default_rng(0)
    for Q, R in CASES:
        a = Acrobot(Q=Q, R=[[R]])
        K, _ = lqr(a, a.x_goal, a.u_goal)

        def pol(t, X, a=a, K=K):
            return np.clip(-a.wrap(X - a.x_goal) @ K.T, a.u_min, a.u_max)
        shares = []
        for X0 in (a.sample_states(a.sample_region, rng, 4000),
                   a.x_goal + rng.uniform(-1, 1, (4000, 4)) * np.array([0.5, 0.5, 2.0, 2.0])):
            r = simulate(a, pol, X0, 6.0, 0.005)
            shares.append(np.mean(np.abs(a.wrap(r.x[:, -1] - a.x_goal)).max(axis=1) < 1e-2))
        print(f"Q = diag{tuple(np.diag(Q).tolist())}, R = {R}: K = {np.round(K, 1).tolist()}, region {shares[0]:.4f}, "
              f"box about upright {shares[1]:.3f}")
