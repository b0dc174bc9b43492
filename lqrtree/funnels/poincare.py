"""The post-impact section of a walker's gait and its certified set E_0 (issue 22; after Manchester's
transverse regions of attraction, with the set fitted to data instead of a Riccati form).

The gait's time-indexed controller (the goal's piece under :class:`~lqrtree.closedloop.Tracker`:
TVLQR about the Hermite nominal, the clock restarted at each strike seen in the state stream, the
system's control rate, the input held and saturated) lives in (x, clock); its strikes are the
guard plane, which the reset maps onto itself, and the post-impact states (clock 0) are a 3-D
section of that flow (coordinates: an orthonormal basis W of the plane in region units about the
gait's post-impact state).  E_0 is the star-shaped part of a level set {phi' Q phi <= 1} on it,
fitted by an SDP to post-impact states of training walkers and synthetic points (those that walk
held; those that fail, and every point whose step lands outside lam E_0, kept out; round by
round), then certified on fresh states: each strikes within 1.5 periods without a fall, with a
step length within 25 % of the gait's, into lam E_0 (lam < 1).  By induction a post-impact state
in E_0 walks for ever, every step gait-like.  Why the post-impact section: within a step the
walker's energy error stretches deviations ~50-fold, which sets mapped into one another at clock
sections must stay thin across; over a whole step the closed loop squashes them onto one slow
direction (docs/walker.md, "The gait's certified set").  Sampled, with a scenario bound: see
:func:`certify_core`.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..closedloop.chain import Chain
from ..closedloop.simulation import rk4_held, simulate
from ..closedloop.tracking import Tracker
from ..systems.base import System
from .geometry import region_scale
from .levelset import LevelSet, fit_invariant_set, in_scaled, sample_set


def plane_basis(D: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """(n, n-1) orthonormal basis, in region units y = D^-1 x, of the hyperplane whose normal
    in x is ``normal`` (its normal in y is D normal)."""
    ny = D * normal
    q, _ = np.linalg.qr(np.column_stack([ny, np.eye(len(D))]))
    return q[:, 1:len(D)]


@dataclass
class GuardSection:
    """The post-impact section of the goal's controller: ``goal`` the goal's chain (its piece's
    grid is the gait), ``D`` the region's margins, ``W`` the guard plane's basis (region units)."""

    goal: Chain
    D: np.ndarray
    W: np.ndarray

    @classmethod
    def of(cls, goal: Chain) -> "GuardSection":
        sys, sol = goal.system, goal.pieces[0].sol
        D = region_scale(sys)
        return cls(goal, D, plane_basis(D, sys.guard_gradient(sol.x0[-1])))

    @property
    def system(self) -> System:
        return self.goal.system

    @property
    def sol(self):
        return self.goal.pieces[0].sol

    @property
    def period(self) -> float:
        return float(self.sol.t[-1] - self.sol.t[0])

    @property
    def dim(self) -> int:
        return self.system.n - 1

    @property
    def origin(self) -> np.ndarray:
        """The gait's post-impact state."""
        return self.sol.x0[0]

    @property
    def pre_origin(self) -> np.ndarray:
        """The gait's pre-impact state."""
        return self.sol.x0[-1]

    def coords(self, X: np.ndarray) -> np.ndarray:
        """Coordinates on the plane of post-impact states X (region units about the gait's)."""
        return ((np.atleast_2d(X) - self.origin) / self.D) @ self.W

    def lift(self, xi: np.ndarray) -> np.ndarray:
        return self.origin + self.D * (np.atleast_2d(xi) @ self.W.T)

    def entry_clock(self, X: np.ndarray) -> np.ndarray:
        """The clock the goal's controller starts fresh states X at (its look-up of the goal's
        rows, refined along the flow: Tracker.enter_rows and entry_clock, the policy's own)."""
        X = np.atleast_2d(np.asarray(X, float))
        tr = Tracker(self.goal)
        tr.reset(len(X))
        tr._enter(np.ones(len(X), dtype=bool), np.zeros(len(X)), X)
        return tr.offset.copy()

    def walk(self, X: np.ndarray, clock) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One rollout of the goal's controller from states X at clocks ``clock`` to their next
        strike: (pre-impact states, ok, strike times); the pre-impact state is the held input's
        RK4 from the sample before the strike (exact for the sampled loop); not ok where the loop
        fell first or did not strike within 1.5 periods of its clock."""
        sys = self.system
        X = np.atleast_2d(np.asarray(X, float))
        B = len(X)
        clock = np.broadcast_to(np.asarray(clock, float), (B,)).copy()
        if not B:
            return np.zeros((0, sys.n)), np.zeros(0, bool), np.zeros(0)
        dt = sys.control_dt
        horizon = float(np.max(1.5 * self.period - clock + 0.1))
        tr = Tracker(self.goal)
        tr.reset(B)
        tr.piece = np.zeros(B, dtype=int)
        tr.offset = clock.copy()
        roll = simulate(sys, tr, X, dt * (np.floor(horizon / dt) + 1), dt)
        first = np.array([ts[0] if ts else np.inf for ts in roll.impact_times])
        fell_by = np.cumsum(~np.all(np.isfinite(roll.x), axis=2) | sys.fallen(roll.x), axis=1) > 0
        struck = np.isfinite(first) & (first <= roll.t[-1])
        b = np.arange(B)
        k = np.clip(np.floor(np.where(struck, first, 0.0) / dt + 1e-12).astype(int), 0, len(roll.t) - 2)
        ok = struck & ~fell_by[b, k]
        pre = np.full((B, sys.n), np.nan)
        if ok.any():
            pre[ok] = rk4_held(sys, roll.x[b[ok], k[ok]], roll.u[b[ok], k[ok]], (first - k * dt)[ok])
        return pre, ok, np.where(ok, first, np.nan)


@dataclass
class CertifyOptions:
    """The sampled certificate of the post-impact set E_0 (:func:`certify_core`)."""

    #: fresh states per round, on E_0's boundary and inside it
    n_boundary: int = 1500
    n_interior: int = 500
    #: one step must take every sampled state into lam E_0
    lam: float = 0.9
    #: step lengths at the strike within this fraction of the gait's (SPEC's success test)
    step_tolerance: float = 0.25
    #: confidence of the scenario bound
    beta: float = 1e-6


def certify_core(cs, ls: LevelSet, rng: np.random.Generator, opts: CertifyOptions | None = None):
    """Fresh i.i.d. states of E_0 (post-impact, clock 0; only those the walker can be in: on the
    guard plane with the swing leg behind, admissible), one step each of the true sampled closed
    loop (the gait's controller as the tree runs it, 1 kHz, saturated): each must strike without
    a fall, with a step length within ``step_tolerance`` of the gait's, and land in lam E_0.
    Returns (ok, report).  The report's ``epsilon_boundary`` / ``epsilon_interior`` are the scenario
    bounds of the two strata: when all N states of a stratum pass, then with confidence 1 - beta
    the states that fail have probability at most epsilon = ln(1/beta) / N under that stratum's
    distribution (directions uniform; on the boundary, or at a uniform fraction of the volume);
    the set was fixed before the draw, so P(all N pass | failing mass > eps) <= (1 - eps)^N <= beta."""
    opts = opts or CertifyOptions()
    sys = cs.system
    xi = sample_set(ls, rng, opts.n_boundary, opts.n_interior)
    X = cs.lift(xi)
    valid = sys.admissible(X) & ~sys.guard_active(X)
    n_b, n_i = int(valid[:opts.n_boundary].sum()), int(valid[opts.n_boundary:].sum())
    xi, X = xi[valid], X[valid]
    pre, ok, t_strike = cs.walk(X, 0.0)
    img = np.full_like(xi, np.nan)
    img[ok] = cs.coords(sys.reset(pre[ok]))
    L = float(sys.step_length(cs.pre_origin))
    steps = np.full(len(xi), np.nan)
    steps[ok] = sys.step_length(pre[ok])
    step_ok = np.abs(steps - L) <= opts.step_tolerance * abs(L)
    lands = in_scaled(ls, img, opts.lam)
    passed = ok & step_ok & lands
    N = len(xi)
    r = np.linalg.norm(img[ok], axis=1)
    ratio = np.full(len(xi), np.nan)
    ratio[ok] = (r / ls.radius(img[ok] / np.maximum(r, 1e-300)[:, None])) ** 2
    report = {"states": int(N), "failed": int((~passed).sum()), "fell_or_stalled": int((~ok).sum()),
              "step_length_off": int((ok & ~step_ok).sum()), "outside_lam_E0": int((ok & ~lands).sum()),
              "lam": opts.lam, "max_image_level": float(np.nanmax(ratio)) if ok.any() else None,
              "epsilon": float(np.log(1 / opts.beta) / N), "beta": opts.beta,
              # the draw is stratified: each stratum's own bound, with confidence 1 - beta each
              "epsilon_boundary": float(np.log(1 / opts.beta) / max(n_b, 1)),
              "epsilon_interior": float(np.log(1 / opts.beta) / max(n_i, 1)),
              "step_length_range": [float(np.nanmin(steps)), float(np.nanmax(steps))] if ok.any() else None}
    return bool(passed.all()), report, {"xi": xi, "img": img, "passed": passed, "pre": pre}


@dataclass
class PoincareData:
    """Post-impact states (section 0, clock 0) and their images one step later: ``xi`` (B, 3)
    in the guard plane's coordinates, ``img`` (NaN where the step failed), ``fails`` (a fall, a
    stall, a step length off the gait's by more than the success test allows, or -- for a
    training state -- any later failure of its walk), ``weight`` (how much the set should hold
    it: a training walker's first post-impact state most)."""

    xi: np.ndarray
    img: np.ndarray
    fails: np.ndarray
    weight: np.ndarray
    first: np.ndarray            #: a training walker's first post-impact state that walked on
    synthetic: np.ndarray        #: drawn on the section, not met by a training walker

    def extend(self, other: "PoincareData") -> "PoincareData":
        return PoincareData(*(np.concatenate([getattr(self, k), getattr(other, k)])
                              for k in ("xi", "img", "fails", "weight", "first", "synthetic")))


def one_step(cs, X: np.ndarray, step_tolerance: float = 0.25):
    """(img coordinates, ok, pre-impact states) of post-impact states X after one step."""
    sys = cs.system
    pre, ok, _ = cs.walk(X, 0.0)
    L = float(sys.step_length(cs.pre_origin))
    ok &= np.abs(np.where(ok, sys.step_length(np.nan_to_num(pre)), np.inf) - L) <= step_tolerance * abs(L)
    img = np.full((len(X), cs.dim), np.nan)
    img[ok] = cs.coords(sys.reset(pre[ok]))
    return img, ok, pre


def poincare_data(cs, X_train: np.ndarray, rng: np.random.Generator, synthetic: int = 8000,
                  steps: int = 10, radius: float = 2.5, smallest: float = 1e-3,
                  first_weight: float = 3.0, synthetic_weight: float = 1.0) -> PoincareData:
    """Training walkers (entered as the controller enters them, then ``steps`` steps, each
    post-impact state with its image; a walker that fails at any step marks all its post-impact
    states failing: none of them may lie in an invariant set) and synthetic post-impact states
    (random directions, radii log-uniform in [smallest, radius] region units, valid post-impact
    states only) with one step each."""
    sys = cs.system
    X_train = np.atleast_2d(X_train)
    c = cs.entry_clock(X_train)
    pre, ok, _ = cs.walk(X_train, c)
    ids = np.nonzero(ok)[0]
    post = sys.reset(pre[ids])
    rec = []
    for s in range(steps):
        img, ok, pre = one_step(cs, post)
        rec.append((cs.coords(post), img, ids, np.full(len(ids), s)))
        ids, post = ids[ok], sys.reset(pre[ok])
    walked = np.zeros(len(X_train), bool)
    walked[ids] = True
    xi, img, src, st = (np.concatenate([r[k] for r in rec]) for k in range(4))
    good = walked[src]
    train = PoincareData(xi, img, ~good, np.where(good, np.where(st == 0, first_weight, 1.0), 0.0), good & (st == 0),
                         np.zeros(len(xi), bool))
    z = rng.standard_normal((synthetic, cs.dim))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    xs = np.exp(rng.uniform(np.log(smallest), np.log(radius), (synthetic, 1))) * z
    Xs = cs.lift(xs)
    valid = sys.admissible(Xs) & ~sys.guard_active(Xs)
    xs, Xs = xs[valid], Xs[valid]
    img, ok, _ = one_step(cs, Xs)
    syn = PoincareData(xs, img, ~ok, np.full(len(xs), synthetic_weight), np.zeros(len(xs), bool),
                       np.ones(len(xs), bool))
    return train.extend(syn)


def build_core(cs, data: PoincareData, rng: np.random.Generator, degree: int = 2, lam_fit: float = 0.8,
               certify: CertifyOptions | None = None, rounds: int = 12, search_factor: int = 3,
               radius: float = 3.0, search_weight: float = 0.5, shape=None, log=None):
    """E_0 by counterexamples, then a confirmation: fit (:func:`fit_invariant_set` on the data's
    pairs); search for counterexamples with ``search_factor`` times the certificate's states;
    while some fail, add the search's states and steps to the data (the failing ones as bad
    points) and fit again; once a search finds none, draw the certificate's own fresh states
    (:func:`certify_core`), whose report is the scenario bound (the set is fixed before that
    draw).  A failed confirmation goes back to the search.  Returns (E_0, the confirmation's
    report, the rounds' record, the data grown)."""
    certify = certify or CertifyOptions()
    search = replace(certify, n_boundary=search_factor * certify.n_boundary,
                     n_interior=search_factor * certify.n_interior)
    record = []
    confirmations = 0
    rep = {}
    for rnd in range(rounds):
        ls, _ = fit_invariant_set(data.xi, data.img, data.fails, data.weight, lam=lam_fit,
                                  radius=radius, degree=degree, shape=shape)
        ok, rep, det = certify_core(cs, ls, rng, search)
        held = int(ls.contains(data.xi[data.first]).sum())
        entry = {"round": rnd, "search_passed": ok, "first_held": held, **{k: rep[k] for k in
                 ("states", "failed", "fell_or_stalled", "step_length_off", "outside_lam_E0", "max_image_level")}}
        if ok:
            confirmations += 1
            ok, rep, det2 = certify_core(cs, ls, rng, certify)
            entry["confirmed"] = ok
            if ok:
                record.append(entry)
                if log:
                    log(entry)
                rep["rounds"] = rnd + 1
                rep["confirmations"] = confirmations
                # one bound per confirmation drawn: beta over all of them is their number times beta
                rep["epsilon_all_confirmations"] = float(np.log(confirmations / certify.beta) / rep["states"])
                return ls, rep, record, data
            det = det2
        record.append(entry)
        if log:
            log(entry)
        n = len(det["xi"])
        new = PoincareData(det["xi"], np.where(det["passed"][:, None], det["img"], np.nan), ~det["passed"],
                           np.where(det["passed"], search_weight, 0.0), np.zeros(n, bool), np.ones(n, bool))
        data = data.extend(new)
    rep["rounds"] = rounds
    rep["certified"] = False
    return ls, rep, record, data


@dataclass
class PostImpactSet:
    """The certified post-impact set E_0 of a gait (:func:`post_impact_set`): its level set on the
    guard section and the certificate's report."""

    section: GuardSection
    level_set: LevelSet
    report: dict

    def contains(self, X: np.ndarray, scale: float = 1.0) -> np.ndarray:
        """Post-impact states X (on the guard plane, swing leg behind, admissible) in scale E_0."""
        sys = self.section.system
        X = np.atleast_2d(X)
        fin = np.all(np.isfinite(X), axis=1)
        out = np.zeros(len(X), bool)
        Xf = X[fin]
        out[fin] = (in_scaled(self.level_set, self.section.coords(Xf), scale) & ~sys.guard_active(Xf)
                    & sys.admissible(Xf))
        return out


def post_impact_set(goal: Chain, seed: int = 0, train: int = 3000, synthetic: int = 8000,
                    degree: int = 2, lam_fit: float = 0.9, lam: float = 0.97,
                    certify: CertifyOptions | None = None, log=None) -> PostImpactSet:
    """E_0 of the goal's gait (the module's docstring): training walkers drawn from the sampling
    region (their own stream ``[seed, 22]``), their post-impact data and synthetic points
    (:func:`poincare_data`), the set by counterexamples and its confirmation (:func:`build_core`).
    RuntimeError when no set is certified."""
    sys = goal.system
    rng = np.random.default_rng([seed, 22])
    cs = GuardSection.of(goal)
    X_train = sys.sample_states(sys.sample_region, rng, train)
    data = poincare_data(cs, X_train, rng, synthetic=synthetic, synthetic_weight=0.1)
    certify = replace(certify or CertifyOptions(), lam=lam)
    ls, rep, rounds, _ = build_core(cs, data, rng, degree=degree, lam_fit=lam_fit, certify=certify,
                                    search_weight=0.05, log=log)
    if rep.get("failed", 1) != 0:
        raise RuntimeError(f"the gait's post-impact set was not certified ({rep.get('rounds')} rounds)")
    return PostImpactSet(cs, ls, dict(rep, degree=degree, lam_fit=lam_fit, train=train, synthetic=synthetic,
                                      record=rounds))
