"""Task planning, eq. (12) and Fig. 5: pick the taught scenario most similar to the current state.

Every scenario's template X_s is placed on the current state and scored by
:mod:`ropecpd.similarity` (eta in [0, 1]). The best one is registered nonrigidly onto the current
state (table-plane rigid stage, then CPD), and that registration is what warps its trajectories.
Below the threshold the decision asks for a recovery demonstration; ``add`` puts the recovery in
the pool at once.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Iterable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from types import MappingProxyType

import numpy as np

from .checks import as_points, positive, positive_int, unit_interval
from .similarity import (
    MU,
    SIGMA_FRACTION,
    TableAlignment,
    TableRegistration,
    TemplateSet,
    register_on_table,
)
from .task import Scenario, Trajectory
from .warp import warp_trajectory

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


@dataclass(frozen=True, eq=False)
class Decision:
    """What the planner chose for one current state."""

    step: str  # name of the most similar scenario
    scenario: Scenario
    similarities: Mapping[str, float]  # {name: eta}, every scenario, in pool order
    needs_recovery: bool  # max eta < threshold
    alignment: TableAlignment  # its table-plane placement and eta
    threshold: float
    _register: Callable[[], TableRegistration] = field(repr=False)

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

    def trajectories(self, spacing: float | None = None) -> dict[str, Trajectory]:
        """The chosen scenario's trajectories warped onto the current state, per arm."""
        trs = self.scenario.trajectories
        return {arm: warp_trajectory(self.registration, tr, spacing) for arm, tr in trs.items()}


class Planner:
    """Scenarios (taught steps and recoveries) and the rule that picks one for a current state.

    All scenarios must have the same node count N and unique names. Per-scenario work that does not
    depend on the current state (centred templates, lengths, self-likelihood distances) is cached.

    threshold: eta below which ``needs_recovery`` (the paper's 80 %). sigma_fraction, mu: the
    similarity's reference sigma (fraction of rope length) and uniform weight. beta, lam, cpd_mu,
    max_iter: the nonrigid CPD of the chosen scenario (beta in units of the current state's RMS
    radius, as ``register(normalize="shared")``).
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
        self._check_pool(pool)
        # (scenarios, templates) swapped as one tuple, so a concurrent plan() sees either pool
        self._state = (pool, TemplateSet.from_states([s.state for s in pool]))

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
        pool, templates = self._state
        new = (*pool, scenario)
        self._check_pool(new)
        self._state = (new, templates.extended(scenario.state))

    def similarities(self, current: np.ndarray) -> dict[str, float]:
        """{name: eta} for the current state (N, 3) metres, without registering."""
        pool, templates = self._state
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
        pool, templates = self._state
        allowed = np.ones(len(pool), dtype=bool)
        if among is not None:
            names = [s.name for s in pool]
            unknown = sorted(set(among) - set(names))
            if unknown or not among:
                raise ValueError(f"among: no scenario named {unknown}" if unknown else "among is empty")
            allowed = np.isin(names, list(among))
        als = templates.compare(Y, sigma_fraction=self.sigma_fraction, mu=self.mu)
        etas = np.array([a.eta for a in als])
        best = int(np.argmax(np.where(allowed, etas, -np.inf)))
        chosen = pool[best]

        def register() -> TableRegistration:
            kw = {"beta": self.beta, "lam": self.lam, "mu": self.cpd_mu, "max_iter": self.max_iter}
            return register_on_table(chosen.state, Y, als[best], **kw)

        sims = MappingProxyType({s.name: float(e) for s, e in zip(pool, etas, strict=True)})
        decision = Decision(
            step=chosen.name,
            scenario=chosen,
            similarities=sims,
            needs_recovery=bool(etas[best] < self.threshold),
            alignment=als[best],
            threshold=self.threshold,
            _register=register,
        )
        if not decision.needs_recovery:
            decision.registration  # noqa: B018 - a step that will be executed is registered now
        return decision
