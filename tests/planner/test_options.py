"""Options are checked where they are made: a typo is an error naming the choices, never a
string that falls through to a default (issue 21), and every combination of the walker's
choices either builds its own certificate or is refused (issue 31)."""
import itertools
import subprocess
import sys

import pytest

from lqrtree.funnels.options import SosOptions, VerifierOptions
from lqrtree.funnels.verifiers import VERIFIERS
from lqrtree.goal.gait import GaitOptions
from lqrtree.planner import BuildOptions, Funnels, WalkerOptions, build_options
from lqrtree.planner.branch import certificate
from lqrtree.systems import get_system
from lqrtree.trajopt import CollocationOptions


@pytest.mark.parametrize("make, words", [
    (lambda: BuildOptions(funnels="shaped"), "unknown funnels 'shaped' (choose from riccati, fitted)"),
    (lambda: BuildOptions(verifier="sampling", funnels="fitted"), "fitted funnels are certified by rollouts"),
    (lambda: WalkerOptions(leads_s=(0.3, -1)), "leads_s must be positive seconds"),
    (lambda: BuildOptions(verifier="lyapunov"), "unknown verifier 'lyapunov'"),
    (lambda: BuildOptions(jump="saltaton"), "unknown jump 'saltaton'"),
    (lambda: BuildOptions(workers=0), "workers must be at least 1"),
    (lambda: VerifierOptions(sos={"saturation": "clip"}), "sos saturation must be one of regions, slab"),
    (lambda: SosOptions(solver="gurobi"), "sos solver must be one of"),
    (lambda: CollocationOptions(solver="knitro"), "unknown collocation solver 'knitro'"),
    (lambda: GaitOptions(jump="reste"), "unknown jump 'reste'"),
])
def test_a_bad_option_is_an_error_where_it_is_made(make, words):
    with pytest.raises(ValueError, match=words.replace("(", r"\(").replace(")", r"\)")):
        make()


def test_the_walkers_default_is_fitted_and_the_papers_verifiers_build_riccati():
    w, p = get_system("compass-gait"), get_system("pendulum")
    opts = build_options(w)
    assert (opts.verifier, opts.funnels) == ("simulation", Funnels.FITTED)
    for v in ("sampling", "sos"):
        assert build_options(w, verifier=v).funnels == Funnels.RICCATI
    assert build_options(p).funnels == Funnels.RICCATI
    # how the funnels are made is part of the options (and so of the tree file and the report)
    js = opts.to_json()
    assert js["funnels"] == "fitted" and js["walker"]["fitted"]["blocks"] == 4
    assert js["entry"]["candidates"] == 256
    assert BuildOptions(**{**js, "collocation": CollocationOptions(**js["collocation"]),
                           "verifier_options": VerifierOptions(**js["verifier_options"])}).to_json() == js
    with pytest.raises(ValueError, match="leads_s is for limit-cycle goals; pendulum has a fixed point"):
        build_options(p, leads_s=(0.3,))
    with pytest.raises(ValueError, match="fitted funnels are for limit-cycle goals"):
        build_options(p, verifier="simulation", funnels="fitted")
    with pytest.raises(TypeError, match="unknown build option 'max_iters'"):
        build_options(p, max_iters=3)
    for retired in ("goal_funnel", "goal_end", "max_strikes", "walker_rollouts", "branch_funnel"):
        with pytest.raises(TypeError, match=f"unknown build option '{retired}'"):
            build_options(w, **{retired: "x"})


@pytest.mark.parametrize("name", ["compass-gait", "pendulum"])
def test_every_pair_of_choices_is_its_own_certificate_or_refused(name):
    """Every (verifier, funnels) pair: refused with a ValueError, or accepted with a certificate
    that no other accepted pair gets (no choice is silently ignored)."""
    sys_ = get_system(name)
    seen = {}
    for verifier, funnels in itertools.product(VERIFIERS, [f.value for f in Funnels]):
        try:
            opts = build_options(sys_, verifier=verifier, funnels=funnels)
        except ValueError as exc:
            assert "fitted funnels" in str(exc)
            assert funnels == "fitted" and (verifier != "simulation" or not sys_.hybrid)
            continue
        assert (opts.verifier, opts.funnels) == (verifier, funnels)
        seen.setdefault(certificate(sys_, opts), []).append((verifier, funnels))
    assert all(len(v) == 1 for v in seen.values()), seen
    assert len(seen) == (4 if sys_.hybrid else 3)


@pytest.mark.parametrize("args, words", [
    (["build", "pendulum", "--funnels", "fitted"], "error: fitted funnels are for limit-cycle goals"),
    (["build", "compass-gait", "--verifier", "sampling", "--funnels", "fitted"],
     "error: fitted funnels are certified by rollouts"),
    (["build", "compass-gait", "--goal-funnel", "fitted"], "error: unrecognized arguments: --goal-funnel"),
])
def test_the_command_line_says_which_flag(tmp_path, args, words):
    res = subprocess.run([sys.executable, "-m", "lqrtree", *args, "--out", str(tmp_path / "o"), "--quiet"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and res.stderr.startswith(words) and len(res.stderr.splitlines()) == 1, res.stderr


def test_build_help_lists_at_most_fourteen_options():
    res = subprocess.run([sys.executable, "-m", "lqrtree", "build", "--help"], capture_output=True, text=True,
                         timeout=60)
    flags = {w.rstrip(",") for line in res.stdout.splitlines() for w in line.split() if w.startswith("-")}
    flags = {f for f in flags if f.startswith("--") or f == "-h"}
    assert res.returncode == 0 and len(flags) <= 14, sorted(flags)
