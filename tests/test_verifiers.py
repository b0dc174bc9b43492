"""The verifiers' one interface: looked up by the names the command line takes."""
import pytest

from lqrtree.funnels.verifiers import VERIFIERS, get_verifier
from lqrtree.planner import BuildOptions, build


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
