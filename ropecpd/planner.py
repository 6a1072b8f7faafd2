"""Task planning, eq. (12) and Fig. 5: pick the taught scenario most similar to the current state.

Every scenario's template X_s is placed on the current state and scored by
:mod:`ropecpd.similarity` (eta in [0, 1]). The best one is registered nonrigidly onto the current
state (table-plane rigid stage, then CPD with a prior that keeps the node order of the two chains,
``register_chain``), and that registration is what warps its trajectories.
Below the threshold the decision asks for a recovery demonstration; ``add`` puts the recovery in
the pool at once.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Iterable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from types import MappingProxyType

import numpy as np

from . import em
from .checks import as_points, non_negative, positive, positive_int, unit_interval
from .cpd import Frame, Registration
from .fast import AutoEStep
from .initialize import polyline_distance
from .similarity import (
    MU,
    SIGMA_FRACTION,
    TableAlignment,
    TableRegistration,
    TemplateSet,
    register_on_table,
)
from .task import Scenario, Trajectory
from .topology import crossing_angle, crossings
from .warp import grasps_on_rope, warp_trajectory

THRESHOLD = 0.8
"""The paper's eta_thre: below it the current state matches no scenario."""
WARP_LAM = 300.0
"""lambda of the nonrigid CPD that registers the chosen template onto the current state (the
warp of eqs. 13-14). The paper's 3 suits tracking (a node chain onto a dense cloud); registering
one 50-node chain onto another lets sigma^2 collapse towards zero within a few EM iterations, so
lambda sigma^2 no longer regularises W, which grows to hundreds, and waypoints 5-10 cm above the
rope moved by up to 3 cm over trial ropes. At 300 the same registrations fit the nodes within
4 mm on average and move those waypoints by 1-2 mm at most; a rigid motion is warped exactly at
any lambda (measured in the repeat runs of issue 8)."""
CROSSING_HEIGHT = 0.004
"""How far apart in height (m, z up) two strands crossing in plan view must be for the planner to
count one as lying on the other (:func:`sure_crossings`' min_height), heights taken over
three nodes (``sure_crossings``): half a diameter of the thinnest rope the cell handles (4 mm in
radius), so that a strand on another (a diameter above it) counts with a tracked chain's height
error of a few millimetres."""
CROSSING_ANGLE = float(np.radians(30.0))
"""The shallowest plan-view angle at which the planner counts two strands as crossing
(``topology.crossing_angle``, over chords of five nodes). Strands lying side by side cross where a
tracked chain wavers, at a few degrees (3 mm of noise over a 10 cm chord: 2-5 degrees); a strand
laid over another crosses it steeply (a loop's crossing is 60-90 degrees)."""


CROSSING_MATCH = 0.1
"""Two crossings of two rope states are the same crossing when both their places along the rope
(segment indices) lie within this share of the chain of each other's: a registration carries a
step onto the rope within a few nodes, and the two strands of a loop's crossing are a loop apart."""


def sure_crossings(
    X: np.ndarray, min_height: float, min_angle: float = CROSSING_ANGLE
) -> tuple[tuple[int, int, int], ...]:
    """(i, j, over) per crossing of a rope state X (N, 3) (``topology.crossings``: segments i < j,
    ``over`` the one on top) whose strands are ``min_height`` or more apart in height and cross at
    ``min_angle`` or steeper, each node's height taken as the mean over it and its chain
    neighbours (a strand laid over another is raised over several nodes; a tracked chain's
    height errs node by node, by a share sqrt(3) less over three)."""
    Z = np.array(X, dtype=np.float64)
    z = np.concatenate([[Z[0, 2]], Z[:, 2], [Z[-1, 2]]])
    Z[:, 2] = (z[:-2] + z[1:-1] + z[2:]) / 3.0
    return tuple(
        (c.i, c.j, c.over)
        for c in crossings(Z)
        if c.height >= min_height and (min_angle <= 0.0 or crossing_angle(Z, c) >= min_angle)
    )


def crossing_conflicts(
    a: tuple[tuple[int, int, int], ...],
    b: tuple[tuple[int, int, int], ...],
    segments: int,
    *,
    reversed: bool = False,
) -> bool:
    """Whether two rope states of ``segments`` + 1 nodes, of :func:`sure_crossings` a and b,
    cross themselves the other way round somewhere: a crossing of a and one of b at the same
    places along the rope (``CROSSING_MATCH``; b's node k is a's node k, or a's node N - 1 - k
    when ``reversed``, as the similarity's alignment found), with the other strand on top. A
    crossing that one state has and the other has not (or sees with its strands level, as a
    tracked chain may where a strand lies half on the other) is no evidence: the plan view,
    which the similarity compares, tells those apart. A crossing the wrong way round has the
    same plan view and leads to another knot, or none."""
    if not a:
        return False
    n = segments
    tol = max(2.0, CROSSING_MATCH * n)
    m = (lambda k: n - 1 - k) if reversed else (lambda k: k)
    for bi, bj, bo in b:
        p, q = sorted((m(bi), m(bj)))
        for i, j, over in a:
            if abs(p - i) <= tol and abs(q - j) <= tol and (m(bo) == p) != (over == i):
                return True
    return False


ORDER_WEIGHT = 1.0
"""kappa of the chain-order prior in the planner's nonrigid registration (``register_chain``):
node n of the placed template is also drawn towards node n of the current state (both are node
chains of the same rope from one end to the other, spaced evenly along it by the tracker), with
kappa times the weight of a node's share of the mixture (about 1 - mu for two chains of N nodes).
At 1 the order counts as much as the nearest-point evidence. Without it (0, plain CPD) the
template is free to slide along a stretch of rope that is straight in both states: where the
rest of the rope differs from the template (a fold made by a recovery rather than by the taught
step), the fit slides the template's end two nodes (4 cm) along the rope, and the warped grasp of
'4 nodes in from the end' lands 6 nodes in (seen in the repeats of issue 8)."""


@dataclass(frozen=True, eq=False)
class Decision:
    """What the planner chose for one current state."""

    step: str  # name of the most similar scenario
    scenario: Scenario
    similarities: Mapping[str, float]  # {name: eta}, every scenario, in pool order
    needs_recovery: bool  # max eta < threshold, or no scenario crosses the rope the way it does
    alignment: TableAlignment  # its table-plane placement and eta
    threshold: float
    _register: Callable[[], TableRegistration] = field(repr=False)
    reason: str = ""  # why a recovery is needed ("" when a scenario was chosen)
    crossed_otherwise: tuple[str, ...] = ()  # scenarios left out: their crossings are ordered differently
    current: np.ndarray | None = field(default=None, repr=False)  # (N, 3) the state planned for

    @cached_property
    def registration(self) -> TableRegistration:
        """The chosen scenario's template registered onto the current state (nonrigid CPD).

        Computed on first use: a decision that only asks for a recovery never needs it.
        """
        return self._register()

    @property
    def eta(self) -> float:
        """Similarity of the chosen scenario."""
        return self.similarities[self.step]

    def expected(self, end: np.ndarray) -> np.ndarray:
        """Where the chosen scenario should leave the rope: ``end`` (N, 3), the state its
        demonstration left the template in (for a taught step, the next step's start or the
        goal), carried through the same registration that warps its trajectories (the warp lays
        the rope where it maps the taught place, eq. 13)."""
        Z = as_points("end", end, dims=(3,), min_points=2)
        return np.asarray(self.registration.transform(Z), dtype=float)

    def trajectories(self, spacing: float | None = None, on_rope: bool = True) -> dict[str, Trajectory]:
        """The chosen scenario's trajectories warped onto the current state, per arm (eqs.
        13-14). on_rope: each grasp then moved onto the rope where the taught one held it, along
        the chains' node order (:func:`ropecpd.warp.grasps_on_rope`), where the registration
        knows the order (:class:`ChainRegistration`) and the decision its current state; False:
        the warp alone, as in the paper."""
        reg = self.registration
        taught = {arm: _sampled(tr, spacing) for arm, tr in self.scenario.trajectories.items()}
        out = {arm: warp_trajectory(reg, tr) for arm, tr in taught.items()}
        if not on_rope or self.current is None or not isinstance(reg, ChainRegistration):
            return out
        X = self.scenario.state
        TX = reg.transform(X)
        return {
            arm: grasps_on_rope(out[arm], tr, X, self.current, reg.reversed, TX) for arm, tr in taught.items()
        }


def off_course(expected: np.ndarray, tracked: np.ndarray) -> np.ndarray:
    """(N,) how far each node of ``expected`` (N, 3), where a step should have left the rope
    (``Decision.expected``), lies from the rope ``tracked`` (M, 3) as the camera sees it after
    the step (the polyline through its nodes), metres.

    Node order plays no part: the tracker's chain slides along the rope while an arm carries
    it (after the knot's ``over-tail`` the tracked nodes lie some five nodes along from where
    the taught states number them), so a node-for-node distance reads a step that worked as
    10 cm off. The price: an end laid onto another strand instead of its own place reads as on
    course where the two lie."""
    E = as_points("expected", expected, dims=(3,), min_points=1)
    T = as_points("tracked", tracked, dims=(3,), min_points=2)
    return polyline_distance(E, T)


def ends_off(expected: np.ndarray, tracked: np.ndarray) -> np.ndarray:
    """(2,) how far the first and the last node of ``expected`` (N, 3) lie from the ends of the
    chain ``tracked`` (M, 3), metres, each end paired with the tracked end nearer it: first
    with first and last with last, or the other way round, whichever pairing is nearer in all.

    What ``off_course`` does not see: an end laid to the side of its place, onto or beside
    another strand, lies near the tracked rope all the same. The chain's ends are the rope's
    ends however its nodes slide along it, so they can be compared directly."""
    E = as_points("expected", expected, dims=(3,), min_points=2)
    T = as_points("tracked", tracked, dims=(3,), min_points=2)
    same = np.linalg.norm(E[[0, -1]] - T[[0, -1]], axis=1)
    turned = np.linalg.norm(E[[0, -1]] - T[[-1, 0]], axis=1)
    return same if same.sum() <= turned.sum() else turned


def _sampled(tr: Trajectory, spacing: float | None) -> Trajectory:
    """``tr`` sampled every ``spacing`` metres (``Trajectory.sample``; None: ``tr`` itself), so
    that the warp carries the path between waypoints too (``warp_trajectory``'s ``spacing``) and
    the grasps are found on the same waypoints."""
    if spacing is None:
        return tr
    s = tr.sample(spacing=positive("spacing", spacing))
    return Trajectory.from_poses(tr.arm, s.positions, s.rotations, s.grippers)


@dataclass(frozen=True, eq=False)
class ChainRegistration(TableRegistration):
    """:class:`TableRegistration` whose nonrigid stage ran with the chain-order prior
    (``register_chain``); ``nonrigid`` is an ordinary CPD result in the current state's working
    frame (``normalize="shared"``), so ``transform`` and ``jacobian`` are CPD's own.

    reversed: template node n was matched with current node N - 1 - n.
    """

    reversed: bool


def register_chain(
    template: np.ndarray,
    current: np.ndarray,
    alignment: TableAlignment,
    *,
    beta: float = 2.0,
    lam: float = WARP_LAM,
    mu: float = 0.1,
    order_weight: float = ORDER_WEIGHT,
    max_iter: int = 60,
    tol: float = 1e-5,
) -> ChainRegistration:
    """Register the node chain ``template`` (N, 3) onto the chain ``current`` (N, 3), metres.

    The template is placed by ``alignment`` (table-plane rigid), then nonrigid CPD runs from
    sigma^2 = the alignment's reference sigma^2 in the current state's working frame (as
    ``register_on_table``), with one term added to the objective of eq. (9): kappa / (2 sigma^2)
    sum_n |y_pi(n) - x_bar_n|^2, node n of the template drawn towards its partner pi(n) in the
    current chain (the same index, or N - 1 - n when the placed template lies along the current
    chain the other way round). The M-step becomes
    ``(diag(P1 + kappa) G + lam sigma2 I) W = P Y + kappa Y_pi - diag(P1 + kappa) X`` (the order
    prior as extra per-node terms of the one EM driver, :class:`ropecpd.em.NodeTerms`); the
    E-step (exact) and the sigma^2 update are CPD's. kappa = ``order_weight`` (0: plain CPD, which lets
    the template slide along the rope; see ``ORDER_WEIGHT``). EM stops when sigma^2 changes by
    at most ``tol`` (working units squared) or after ``max_iter`` iterations.
    """
    X0 = as_points("template", template, dims=(3,), min_points=2)
    Y0 = as_points("current", current, dims=(3,), min_points=2)
    if X0.shape != Y0.shape:
        raise ValueError(f"template {X0.shape} and current {Y0.shape} must be chains of equal length")
    kappa = non_negative("order_weight", order_weight)
    placed = X0 @ alignment.R.T + alignment.t
    frame = Frame.of(placed, Y0, "shared")
    offset, scale = frame.dst_offset, frame.dst_scale
    X = (placed - offset) / scale
    Y = (Y0 - offset) / scale
    N = X.shape[0]
    rev = float(((X - Y[::-1]) ** 2).sum()) < float(((X - Y) ** 2).sum())
    Ypi = Y[::-1] if rev else Y
    estep = AutoEStep(Y, N, mu, "dense")  # CPD's exact E-step (eqs. 3-4)
    order = em.NodeTerms(weight=np.full(N, kappa), target=Ypi)
    mstep = em.NonrigidMStep(X, em.Kernel(em.gaussian_kernel(X, X, beta)), lam, estep.y2, 1e-12, terms=order)
    sig2 = max(alignment.sigma**2 / scale**2, 1e-12)
    run = em.run(estep, mstep, mstep.start(sig2), max_iter=max_iter, stop=em.Sigma2Stop(tol))
    method = f"dense+order(kappa={kappa:g})"
    nonrigid = Registration.from_run(run, estep, mstep, frame, beta=float(beta), mu=mu, method=method)
    return ChainRegistration(alignment.R.copy(), alignment.t.copy(), nonrigid, rev)


class Planner:
    """Scenarios (taught steps and recoveries) and the rule that picks one for a current state.

    All scenarios must have the same node count N and unique names. Per-scenario work that does not
    depend on the current state (centred templates, lengths, self-likelihood distances) is cached.

    threshold: eta below which ``needs_recovery`` (the paper's 80 %). sigma_fraction, mu: the
    similarity's reference sigma (fraction of rope length) and uniform weight. beta, lam, cpd_mu,
    max_iter: the nonrigid CPD of the chosen scenario (beta in units of the current state's RMS
    radius, as ``register(normalize="shared")``). order_weight: kappa of its chain-order prior
    (``ORDER_WEIGHT``; 0 registers with plain CPD, ``register_on_table``).

    crossing_height: a scenario whose rope crosses itself otherwise than the current one (other
    crossings, in another order along the rope, or a strand on top that is below in the other:
    :func:`crossing_conflicts` with this min_height, ``CROSSING_HEIGHT``: a crossing at the same
    places along the rope with the other strand on top) is never chosen, however similar its plan
    view: a crossing the wrong way round leads to another knot, or none. When
    no scenario is left, or the best left is below the threshold, the decision asks for a
    recovery and says why. None: plain eq. (12), crossings not compared.
    """

    def __init__(
        self,
        scenarios: Iterable[Scenario],
        threshold: float = THRESHOLD,
        *,
        sigma_fraction: float = SIGMA_FRACTION,
        mu: float = MU,
        beta: float = 2.0,
        lam: float = WARP_LAM,
        cpd_mu: float = 0.1,
        max_iter: int = 60,
        order_weight: float = ORDER_WEIGHT,
        crossing_height: float | None = CROSSING_HEIGHT,
    ) -> None:
        pool = tuple(scenarios)
        if not pool:
            raise ValueError("a planner needs at least one scenario")
        threshold = float(threshold)
        if not 0.0 <= threshold <= 1.0:
            raise ValueError(f"threshold must lie in [0, 1], got {threshold!r}")
        self.threshold = threshold
        self.sigma_fraction = positive("sigma_fraction", sigma_fraction)
        self.mu = unit_interval("mu", mu)
        self.beta = positive("beta", beta)
        self.lam = positive("lam", lam)
        self.cpd_mu = unit_interval("cpd_mu", cpd_mu)
        self.max_iter = positive_int("max_iter", max_iter)
        self.order_weight = non_negative("order_weight", order_weight)
        self.crossing_height = (
            None if crossing_height is None else non_negative("crossing_height", crossing_height)
        )
        self._check_pool(pool)
        # (scenarios, templates, their crossings) swapped as one tuple, so a concurrent plan()
        # sees either pool
        self._state = (pool, TemplateSet.from_states([s.state for s in pool]), self._codes(pool))

    def _codes(self, pool: tuple[Scenario, ...]) -> tuple[object, ...]:
        """Each scenario's :func:`sure_crossings` (None each when crossings are not compared)."""
        if self.crossing_height is None:
            return (None,) * len(pool)
        return tuple(sure_crossings(s.state, self.crossing_height) for s in pool)

    @staticmethod
    def _check_pool(pool: tuple[Scenario, ...]) -> None:
        names: set[str] = set()
        for i, s in enumerate(pool):
            if not isinstance(s, Scenario):
                raise ValueError(f"scenarios[{i}] is a {type(s).__name__}, not a Scenario")
            if s.name in names:
                raise ValueError(f"duplicate scenario name {s.name!r}")
            names.add(s.name)
            if s.n_nodes != pool[0].n_nodes:
                raise ValueError(
                    f"scenario {s.name!r} has {s.n_nodes} nodes, {pool[0].name!r} has {pool[0].n_nodes}"
                )

    @property
    def scenarios(self) -> tuple[Scenario, ...]:
        return self._state[0]

    @property
    def n_nodes(self) -> int:
        return self._state[0][0].n_nodes

    def __len__(self) -> int:
        return len(self._state[0])

    def add(self, scenario: Scenario) -> None:
        """Add a scenario (typically a recovery); it takes part in the next ``plan``."""
        pool, templates, codes = self._state
        new = (*pool, scenario)
        self._check_pool(new)
        self._state = (new, templates.extended(scenario.state), (*codes, *self._codes((scenario,))))

    def similarities(self, current: np.ndarray) -> dict[str, float]:
        """{name: eta} for the current state (N, 3) metres, without registering."""
        pool, templates, _ = self._state
        als = templates.compare(self._current(current), sigma_fraction=self.sigma_fraction, mu=self.mu)
        return {s.name: a.eta for s, a in zip(pool, als, strict=True)}

    def _current(self, current: np.ndarray) -> np.ndarray:
        Y = as_points("current", current, dims=(3,), min_points=2)
        if Y.shape[0] != self.n_nodes:
            raise ValueError(f"current has {Y.shape[0]} nodes, the scenarios have {self.n_nodes}")
        return Y

    def plan(self, current: np.ndarray, among: Collection[str] | None = None) -> Decision:
        """Decision for the current rope state (N, 3) metres: eq. (12) plus the failure test.

        among: choose only from the scenarios of these names (None: from all); the similarities
        are still given for every scenario. ``ValueError`` for a name the pool does not hold or
        an empty ``among``."""
        Y = self._current(current)
        pool, templates, codes = self._state
        allowed = np.ones(len(pool), dtype=bool)
        if among is not None:
            names = [s.name for s in pool]
            unknown = sorted(set(among) - set(names))
            if unknown or not among:
                raise ValueError(f"among: no scenario named {unknown}" if unknown else "among is empty")
            allowed = np.isin(names, list(among))
        als = templates.compare(Y, sigma_fraction=self.sigma_fraction, mu=self.mu)
        etas = np.array([a.eta for a in als])
        otherwise: tuple[str, ...] = ()
        same = allowed
        if self.crossing_height is not None:
            now = sure_crossings(Y, self.crossing_height)
            n = len(Y) - 1
            crossed = np.array(
                [
                    not crossing_conflicts(c, now, n, reversed=a.reversed)
                    for c, a in zip(codes, als, strict=True)
                ]
            )
            otherwise = tuple(s.name for s, a, c in zip(pool, allowed, crossed, strict=True) if a and not c)
            if (allowed & crossed).any():
                same = allowed & crossed
        best = int(np.argmax(np.where(same, etas, -np.inf)))
        first = int(np.argmax(np.where(allowed, etas, -np.inf)))
        if etas[best] < self.threshold and pool[first].name in otherwise:
            best = first  # none like it crosses as the rope does: say so of the most similar
        chosen = pool[best]
        reason = ""
        if chosen.name in otherwise:
            reason = (
                f"the most similar step, {chosen.name} at {etas[best]:.0%}, crosses otherwise: a "
                "crossing the other way round from the rope's, and no other step reaches "
                f"{self.threshold:.0%}"
            )
        elif etas[best] < self.threshold:
            reason = f"best similarity {chosen.name} at {etas[best]:.0%} is below {self.threshold:.0%}"

        def register() -> TableRegistration:
            kw = {"beta": self.beta, "lam": self.lam, "mu": self.cpd_mu, "max_iter": self.max_iter}
            if self.order_weight > 0:
                return register_chain(chosen.state, Y, als[best], order_weight=self.order_weight, **kw)
            return register_on_table(chosen.state, Y, als[best], **kw)

        sims = MappingProxyType({s.name: float(e) for s, e in zip(pool, etas, strict=True)})
        decision = Decision(
            step=chosen.name,
            scenario=chosen,
            similarities=sims,
            needs_recovery=bool(reason),
            alignment=als[best],
            threshold=self.threshold,
            _register=register,
            reason=reason,
            crossed_otherwise=otherwise,
            current=Y,
        )
        if not decision.needs_recovery:
            decision.registration  # noqa: B018 - a step that will be executed is registered now
        return decision
