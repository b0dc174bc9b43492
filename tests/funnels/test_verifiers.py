"""The certifiers' one interface: looked up by the names the command line takes and the build's
funnels, each returning a typed certificate."""
import numpy as np
import pytest

from lqrtree.control import lqr, tvlqr
from lqrtree.funnels.certificate import Branch, Certificate, Stats
from lqrtree.funnels.sampling import sampling_certificate, sampling_rho
from lqrtree.funnels.verifiers import VERIFIERS, certifier, get_verifier
from lqrtree.planner import BuildOptions, build, certify_branch
from lqrtree.planner.branch import certificate, falsifies, to_goal
from lqrtree.systems import get_system
from lqrtree.trajopt import collocate


def test_every_name_gives_its_verifier():
    assert VERIFIERS == ("sampling", "simulation", "sos")
    for name in VERIFIERS:
        v = get_verifier(name)
        assert v.name == name
        assert v.falsifies_by_tree == (name == "simulation")


def test_an_unknown_name_is_an_error_naming_the_valid_ones():
    with pytest.raises(ValueError, match="unknown verifier 'lyapunov' .*sampling, simulation, sos"):
        get_verifier("lyapunov")
    with pytest.raises(ValueError, match="unknown verifier"):
        build("pendulum", BuildOptions(verifier="lyapunov"))


def test_the_registry_picks_a_branchs_certifier_by_the_build():
    pend, walker = get_system("pendulum"), get_system("compass-gait")
    assert certifier(pend, "sampling") is get_verifier("sampling")
    assert certifier(pend, "simulation").later and not certifier(pend, "simulation", tree_falsification=False).later
    assert not certifier(walker, "simulation").later          # never on walkers
    fitted = certifier(walker, "simulation", "fitted")
    assert fitted.fitted and not fitted.later and not certifier(pend, "simulation", "fitted").fitted
    opts = BuildOptions(verifier="simulation", funnels="fitted")
    assert to_goal(walker, opts) and not falsifies(walker, opts)
    assert certificate(walker, opts) == fitted.describe(walker)
    assert certificate(walker, BuildOptions(verifier="sos")).endswith("(the strike by rollouts and SoS)")


@pytest.fixture(scope="module")
def branch():
    p = get_system("pendulum")
    res = collocate(p, np.array([2.0, 2.0]), p.x_goal)
    assert res.success
    return p, tvlqr(p, res.trajectory, lqr(p, p.x_goal, p.u_goal)[1])[0]


def test_a_branch_gets_a_typed_certificate_with_the_levels_of_its_algorithm(branch):
    p, sol = branch
    cert = certify_branch(p, [sol], 0.5, BuildOptions(verifier="sampling"), np.random.default_rng(3))
    assert isinstance(cert, Certificate) and cert.certifier == "sampling" and cert.forms is None
    assert cert.stats == Stats(rounds=1)
    np.testing.assert_array_equal(cert.rhos[0], sampling_rho(p, sol, 0.5, BuildOptions().verifier_options,
                                                             np.random.default_rng(3)))
    same = sampling_certificate(Branch(p, [sol], 0.5, np.random.default_rng(3)))
    np.testing.assert_array_equal(same.rhos[0], cert.rhos[0])
    later = certify_branch(p, [sol], 0.5, BuildOptions(verifier="simulation"), np.random.default_rng(3))
    assert later.rhos[0][-1] == 0.5 and np.all(later.rhos[0][:-1] == BuildOptions().verifier_options.sim_rho_init)
    assert later.record()["verifier"] == later.certifier and later.record()["level"] == 0.5
