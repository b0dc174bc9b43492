"""Fixed-point trees' policies inside Drake's own Simulator: pydrake's PendulumPlant, and the
cart-pole MultibodyPlant parsed from Drake's cart_pole.sdf.  The policy only sees (t, x) at its
own sample times (SPEC §4); from states drawn in the funnels it must reach the goal, and agree
with lqrtree's own simulation of the same closed loops."""
import numpy as np
import pytest

from lqrtree.evaluation import funnel_states, success, rollouts
from lqrtree.closedloop.simulation import Rollout
from lqrtree.planner import build_options


def _drake_rollouts(tree, add_plant, X0, duration):
    """One Drake plant per initial state, all in one diagram with one policy system that runs a
    TreeController per plant every ``control_dt`` (zero-order hold), logging the states it sees.
    ``add_plant(builder)`` adds a plant and returns (plant, state output port, input port,
    function setting the plant's state in its context)."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder, LeafSystem

    sys_ = tree.system
    n, m, N, dt = sys_.n, sys_.m, len(X0), sys_.control_dt
    steps = int(round(duration / dt)) + 1
    log = np.full((N, steps, n), np.nan)
    ctrls = [tree.controller() for _ in range(N)]
    for c in ctrls:
        c.reset()

    class Policy(LeafSystem):
        def __init__(self):
            super().__init__()
            self.ins = [self.DeclareVectorInputPort(f"x{i}", n) for i in range(N)]
            self.DeclareDiscreteState(N * m)
            self.DeclarePeriodicDiscreteUpdateEvent(dt, 0.0, self.update)
            for i in range(N):
                self.DeclareVectorOutputPort(
                    f"u{i}", m, lambda ctx, out, i=i: out.SetFromVector(
                        ctx.get_discrete_state_vector().value()[i * m:(i + 1) * m]))

        def update(self, ctx, dstate):
            t = ctx.get_time()
            k = int(round(t / dt))
            u = np.empty(N * m)
            for i in range(N):
                x = np.array(self.ins[i].Eval(ctx))
                if k < steps:
                    log[i, k] = x
                u[i * m:(i + 1) * m] = ctrls[i](t, x)
            dstate.get_mutable_vector().SetFromVector(u)

    b = DiagramBuilder()
    pol = b.AddSystem(Policy())
    plants = []
    for i in range(N):
        plant, out_port, in_port, set_state = add_plant(b)
        b.Connect(out_port, pol.get_input_port(i))
        b.Connect(pol.get_output_port(i), in_port)
        plants.append((plant, set_state))
    diagram = b.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    for (plant, set_state), x0 in zip(plants, X0):
        set_state(diagram.GetMutableSubsystemContext(plant, ctx), x0)
    sim.get_mutable_integrator().set_target_accuracy(1e-7)
    sim.get_mutable_integrator().set_maximum_step_size(dt)
    sim.AdvanceTo((steps - 1) * dt + 0.5 * dt)
    return Rollout(np.arange(steps) * dt, log, np.zeros((N, steps, m)), np.zeros(N, dtype=int),
                   ~np.all(np.isfinite(log), axis=(1, 2)), [[] for _ in range(N)])


def _check_against_ours(tree, add_plant, X0, tol):
    duration = tree.horizon()
    drake = _drake_rollouts(tree, add_plant, X0, duration)
    ours = rollouts(tree, X0, duration=duration)
    ok_drake, ok_ours = success(tree, drake), success(tree, ours)
    assert ok_drake.mean() >= 0.98 and ok_ours.mean() >= 0.98
    assert np.mean(ok_drake == ok_ours) >= 0.98
    # the same closed loops, state by state (both hold the input over each control period)
    k = min(drake.x.shape[1], ours.x.shape[1])
    gap = np.abs(tree.system.wrap(drake.x[:, :k] - ours.x[:, :k])).max(axis=(1, 2))
    assert np.mean(gap < tol) >= 0.98, np.sort(gap)[-5:]


def test_pendulum_tree_in_drakes_pendulum_plant(small_pendulum_tree):
    from pydrake.examples import PendulumPlant
    tree, _, _ = small_pendulum_tree
    X0 = funnel_states(tree, np.random.default_rng(21), 50)

    def add_plant(b):
        plant = b.AddSystem(PendulumPlant())        # m 1, l 0.5, b 0.1, g 9.81: ours
        return plant, plant.get_state_output_port(), plant.get_input_port(0), \
            lambda c, x: c.SetContinuousState(x)
    _check_against_ours(tree, add_plant, X0, tol=1e-3)


@pytest.fixture(scope="module")
def cart_pole_tree():
    """The cart-pole's goal and one verified swing-up branch (sampling verifier)."""
    from lqrtree.planner import snapshot, extend, goal_tree
    from lqrtree.systems import get_system
    cp = get_system("cart-pole")
    opts = build_options(cp, verifier="sampling")
    tree = goal_tree(cp, opts, np.random.default_rng(0))
    ext = extend(cp, snapshot(tree), np.array([0.3, 0.4, 0.0, 0.0]), [0, 1], opts)
    assert ext.success, ext.reason
    tree.add_node(ext.sols, ext.rhos, ext.parent_row)
    return tree


def test_cart_pole_tree_in_drakes_multibody_plant(cart_pole_tree):
    from pydrake.common import FindResourceOrThrow
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import MultibodyPlant
    sdf = FindResourceOrThrow("drake/examples/multibody/cart_pole/cart_pole.sdf")
    tree = cart_pole_tree
    X0 = funnel_states(tree, np.random.default_rng(22), 50)
    assert np.mean([tree.pieces[tree.flat().piece[tree.nearest(x)]].node > 0 for x in X0]) > 0.5

    def add_plant(b):
        plant = b.AddSystem(MultibodyPlant(0.0))
        Parser(plant).AddModels(sdf)
        plant.Finalize()
        return plant, plant.get_state_output_port(), plant.get_actuation_input_port(), \
            lambda c, x: plant.SetPositionsAndVelocities(c, x)      # [x, theta, xdot, thetadot]: ours
    _check_against_ours(tree, add_plant, X0, tol=1e-2)


@pytest.fixture(scope="module")
def acrobot_tree():
    """The acrobot's goal and one verified branch to it (sampling verifier: certified funnels)."""
    from lqrtree.planner import snapshot, extend, goal_tree
    from lqrtree.systems import get_system
    ac = get_system("acrobot")
    opts = build_options(ac, verifier="sampling")
    tree = goal_tree(ac, opts, np.random.default_rng(0))
    ext = extend(ac, snapshot(tree), np.array([np.pi - 0.6, 0.5, 0.0, 0.0]), [0, 1], opts)
    assert ext.success, ext.reason
    tree.add_node(ext.sols, ext.rhos, ext.parent_row)
    return tree


def test_acrobot_tree_in_drakes_acrobot_plant(acrobot_tree):
    from pydrake.examples import AcrobotPlant
    tree = acrobot_tree
    X0 = funnel_states(tree, np.random.default_rng(23), 30)

    def add_plant(b):
        plant = b.AddSystem(AcrobotPlant())     # [theta1, theta2, theta1dot, theta2dot]: ours
        return plant, plant.get_output_port(0), plant.get_input_port(0), lambda c, x: c.SetContinuousState(x)
    _check_against_ours(tree, add_plant, X0, tol=1e-2)


def test_drake_controller_runs_a_tree_in_a_diagram(acrobot_tree):
    # the documented public way (lqrtree.interop): the tree's policy as a LeafSystem, zero-order
    # hold at its control_dt, in Drake's Simulator, from a state on the branch: it ends upright
    from pydrake.examples import AcrobotPlant
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from lqrtree.interop import drake_controller
    tree = acrobot_tree
    branch = tree.pieces[-1]
    b = DiagramBuilder()
    plant = b.AddSystem(AcrobotPlant())
    ctrl = b.AddSystem(drake_controller(tree))
    b.Connect(plant.get_output_port(0), ctrl.get_input_port(0))
    b.Connect(ctrl.get_output_port(0), plant.get_input_port(0))
    diagram = b.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    x0 = branch.sol.x0[0]
    diagram.GetMutableSubsystemContext(plant, ctx).SetContinuousState(x0)
    sim.AdvanceTo(tree.horizon())
    x_end = diagram.GetSubsystemContext(plant, ctx).get_continuous_state_vector().CopyToVector()
    assert np.abs(tree.system.wrap(x_end - tree.system.x_goal)).max() < 1e-2, x_end
    with pytest.raises(ValueError, match="needs n, m and a positive dt"):
        drake_controller(lambda t, x: np.zeros(1))
