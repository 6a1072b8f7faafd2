"""Similarity of two rope states, eq. (11) of Tang, Wang & Tomizuka (RA-L 2018), made well defined.

The paper's eta = Q_tt / Q_ts divides two log-likelihoods whose sign and scale change with sigma^2
and with the units. Here Q is fixed as follows, so that eta lies in [0, 1], eta(X, X) = 1, and the
80 % threshold means the same for every rope and every task.

1. **Scale.** sigma = ``SIGMA_FRACTION`` * L, L the mean arc length of the two node chains
   (metres). Both Q's use this one sigma; nothing depends on the units or on N.
2. **Placement.** The template X (N, 3) is first placed on the current state Y (N, 3) by a rigid
   motion of the table plane: a rotation about the world z axis (z up) and a 3-D translation. It is
   started from the ordered-node (Kabsch) fit (the reversed node order only where it fits much
   better, so symmetric shapes keep the tracker's order), and refined by rigid
   CPD EM at the fixed sigma (over-relaxed, at most ``MAX_ITER`` iterations, the first ones on
   every other node; like CPD itself a local search). Flipping the rope over is not allowed: it
   would swap crossings and turn grippers upside down, and it is ambiguous for a straight rope.
3. **Likelihood.** The mixture of eq. (2)-(3): N Gaussians of variance sigma^2 with weight
   (1 - mu) / N and a uniform component of weight mu = ``MU`` over a cube of side L
   (density 1 / L^3). l(Y | X) is the mean over the points of Y of their log density under the
   mixture centred on X, in nats per point. No smoothness term: the nonrigid stage can bend any
   rope onto any other, so what counts is how much bending the rigidly placed template would need.
4. **Q and eta.** Two per-point log-likelihood ratios, each of a state under the other's mixture
   against that state under its own (registering X_t to itself is the identity, as in the paper):
   fit_current = l(Y | TX) - l(Y | Y) and fit_template = l(TX | Y) - l(X | X), nats per point.
   eta = min(1, exp(min(fit_current, fit_template))): the paper's Q_tt / Q_ts becomes the ratio of
   geometric-mean per-point likelihoods exp(Q / N), which has a fixed sign and scale. Taking the
   worse direction catches what one direction alone misses: a template with parts the current
   state lacks, or rope doubled where the other has one strand (in an average the two density
   ratios would cancel). The placement T maximises the mean of the two (smooth, symmetric under
   T -> T^-1), so for identical shapes the identity is a stationary point: exact rigid motions
   are recovered exactly and eta(X, X) = 1 to round-off.

**Calibration.** For two chains an RMS distance d apart (each node to the nearest part of the
other chain, d small against the shape's features), each fit is about -d^2 / (2 sigma^2), so
eta ~= exp(-d^2 / (2 sigma^2)) with d the larger of the two directions' RMS distances. With
``SIGMA_FRACTION`` = 0.045 the paper's 80 % threshold sits at d = 0.67 sigma = 3 % of the rope
length (3 cm on a 1 m rope, 1.5 node spacings at N = 50); eta = 0.9 at 2.1 % and 0.5 at 5.3 %.
Tracking noise of 3 mm per node costs less than 1 %. The 3 % was chosen from the task (about half
the jaw width of the paper's grippers), before and not from any benchmark. Rope doubled onto a
single strand halves the density: fit -0.69, eta <= 0.5, however close the strands lie.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .checks import as_points, positive, positive_int, unit_interval
from .cpd import Registration, register

SIGMA_FRACTION = 0.045
"""Reference sigma of the similarity as a fraction of the rope's arc length."""
MU = 0.1
"""Weight of the uniform (outlier) component in the similarity's mixture."""
MAX_ITER = 8
"""Most EM iterations of the table-plane alignment."""
TOL = 1e-5
"""Stop the alignment when Q_ts changes by less than this, in nats per point."""
RELAX = 1.8
"""Over-relaxation of the alignment's EM steps (1 is plain EM); the best visited Q is kept."""
REVERSE_MARGIN = 0.5
"""The template's node order is reversed only if that ordered RMS fit is below this fraction."""
Q_ROUNDOFF = 1e-6
"""A searched pose replaces the best so far only if Q_ts rises by more than this (nats per point)."""
FINE_ITER = 2
"""Of ``max_iter``, the last iterations run on all nodes; the first ones on every other node."""
COARSE_MIN_NODES = 15
"""The coarse stage runs only when it keeps at least this many nodes."""


def rope_length(state: np.ndarray) -> float:
    """Arc length of an ordered node chain (N, 3), in its units."""
    X = as_points("state", state, dims=(3,), min_points=2)
    return float(np.linalg.norm(np.diff(X, axis=0), axis=1).sum())


def _check_pair(template: object, current: object) -> tuple[np.ndarray, np.ndarray]:
    X = as_points("template", template, dims=(3,), min_points=2)
    Y = as_points("current", current, dims=(3,), min_points=2)
    if X.shape != Y.shape:
        raise ValueError(
            f"template and current must have the same number of nodes, got {X.shape[0]} and {Y.shape[0]}"
        )
    return X, Y


def _rot_z(theta: np.ndarray) -> np.ndarray:
    """(B, 3, 3) rotations about z by theta (B,) radians."""
    c, s = np.cos(theta), np.sin(theta)
    R = np.zeros((len(theta), 3, 3))
    R[:, 0, 0] = c
    R[:, 0, 1] = -s
    R[:, 1, 0] = s
    R[:, 1, 1] = c
    R[:, 2, 2] = 1.0
    return R


def _procrustes_z(
    w_sum_n: np.ndarray, w_sum_m: np.ndarray, WY: np.ndarray, A: np.ndarray, Y: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted yaw Procrustes: R (B, 3, 3), t (B, 3) maximising sum_nm w_nm y_m . (R a_n + t) - ...

    w_sum_n (B, N) = sum_m w, w_sum_m (B, M) = sum_n w, WY (B, N, 3) = w @ Y, A (B, N, 3), Y (M, 3).
    """
    Np = w_sum_n.sum(axis=1)
    ma = np.einsum("bn,bnd->bd", w_sum_n, A) / Np[:, None]
    my = w_sum_m @ Y / Np[:, None]
    C = np.einsum("bni,bnj->bij", WY, A) - Np[:, None, None] * my[:, :, None] * ma[:, None, :]
    R = _rot_z(np.arctan2(C[:, 1, 0] - C[:, 0, 1], C[:, 0, 0] + C[:, 1, 1]))
    return R, my - np.einsum("bij,bj->bi", R, ma)


def _sq_dists(A: np.ndarray, Y: np.ndarray, y2: np.ndarray) -> np.ndarray:
    """(B, N, M) squared distances between A (B, N, 3) and Y (M, 3); y2 = |y|^2 (M,)."""
    d2 = A @ Y.T
    d2 *= -2.0
    d2 += np.einsum("bnd,bnd->bn", A, A)[:, :, None]
    d2 += y2
    return np.maximum(d2, 0.0, out=d2)


def _self_loglik(d2: np.ndarray, sigma2: np.ndarray, log_u: np.ndarray, mu: float) -> np.ndarray:
    """(B,) l(X | X) from the (B, N, N) self distances of each set."""
    n = d2.shape[1]
    with np.errstate(divide="ignore"):
        lg = np.log(np.exp(d2 * (-0.5 / sigma2)[:, None, None]).sum(axis=2))
    lg += (math.log((1.0 - mu) / n) - 1.5 * np.log(2.0 * math.pi * sigma2))[:, None]
    return np.logaddexp(lg, (math.log(mu) + log_u)[:, None]).mean(axis=1) if mu > 0 else lg.mean(axis=1)


def _estep(
    A: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    Y: np.ndarray,
    consts: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    dtype: type,
) -> tuple[np.ndarray, ...]:
    """Q_ts (S,) of templates A (S, N, 3) placed by R, t on Y (M, 3), with its kernel terms.

    Returns q, E (S, N, M) = exp(-d^2 / 2 sigma^2), its column and row sums, and the log densities
    of Y under the template mixture (S, M) and of the placed nodes under Y's (S, N). The kernel is
    formed in ``dtype`` (float32 while searching, float64 for the reported Q).
    """
    inv, c_t, c_s, log_mu_u = consts
    S, N, _ = A.shape
    TA = (A @ R.transpose(0, 2, 1) + t[:, None]).astype(dtype, copy=False)
    Yd = Y.astype(dtype, copy=False)
    E = (TA.reshape(S * N, 3) @ Yd.T).reshape(S, N, -1)
    E *= -2.0
    E += np.einsum("bnd,bnd->bn", TA, TA)[:, :, None]
    E += np.einsum("md,md->m", Yd, Yd)
    np.maximum(E, 0.0, out=E)
    E *= inv.astype(dtype)[:, None, None]
    np.exp(E, out=E)
    col = E.sum(axis=1, dtype=np.float64)
    row = E.sum(axis=2, dtype=np.float64)
    with np.errstate(divide="ignore"):
        lp_t = np.logaddexp(np.log(col) + c_t[:, None], log_mu_u[:, None])
        lp_s = np.logaddexp(np.log(row) + c_s[:, None], log_mu_u[:, None])
    q = 0.5 * (lp_t.mean(axis=1) + lp_s.mean(axis=1))
    return q, E, lp_t, lp_s


def _consts(
    sigma2: np.ndarray, log_mu_u: np.ndarray, mu: float, N: int, M: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(-1 / 2 sigma^2, log mixture weight x Gaussian norm for N and M centres, log mu U)."""
    lg = -1.5 * np.log(2.0 * math.pi * sigma2)
    return -0.5 / sigma2, math.log((1.0 - mu) / N) + lg, math.log((1.0 - mu) / M) + lg, log_mu_u


def _search(
    A: np.ndarray,
    Y: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    sigma2: np.ndarray,
    log_mu_u: np.ndarray,
    mu: float,
    max_iter: int,
    tol: float,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Over-relaxed EM on Q_ts for yaw R (S, 3, 3) and t (S, 3); returns the best visited and the
    iterations run. Templates whose Q changed by <= tol drop out of the batch.

    Not :func:`ropecpd.em.run`, and :func:`_estep` is not CPD's E-step, on purpose: this is one
    search over all S templates at once (one (S, N, M) kernel block per iteration, which is what
    keeps ``Planner.plan`` with ten scenarios within a few milliseconds), of a different
    objective at a fixed sigma: the mean of the two directions' per-point log-likelihoods
    (template under the current state's mixture and back), so the weights are E (a_m + b_n),
    with no sigma^2 update; the M-step is a yaw-only Procrustes (:func:`_procrustes_z`) and the
    step is over-relaxed, keeping the best Q visited. What it shares with CPD is the mixture of
    eqs. (2)-(3) and its notation."""
    S, N, _ = A.shape
    M = Y.shape[0]
    R, t = R.copy(), t.copy()
    best_q = np.full(S, -np.inf)
    best_R, best_t = R.copy(), t.copy()
    q_old = np.full(S, np.inf)
    act = np.arange(S)
    c0 = A.mean(axis=1)  # over-relaxation rotates about the template's centroid
    Y32 = Y.astype(np.float32)
    it = 0
    while True:
        inv, c_t, c_s, lmu = _consts(sigma2[act], log_mu_u[act], mu, N, M)
        q, E, lp_t, lp_s = _estep(A[act], R[act], t[act], Y, (inv, c_t, c_s, lmu), np.float32)
        better = q > best_q[act] + Q_ROUNDOFF  # float32 round-off must not move an exact start
        idx = act[better]
        best_q[idx], best_R[idx], best_t[idx] = q[better], R[idx], t[idx]
        moving = np.abs(q - q_old[act]) > tol
        q_old[act] = q
        if it >= max_iter or not moving.any():
            break
        it += 1
        act, E, lp_t, lp_s = act[moving], E[moving], lp_t[moving], lp_s[moving]
        c_t, c_s = c_t[moving], c_s[moving]
        B = len(act)
        # posteriors of both directions, each weighted 1 / (2 * points): w_nm = E_nm (a_m + b_n)
        a = np.exp(c_t[:, None] - lp_t) / (2 * M)
        b = np.exp(c_s[:, None] - lp_s) / (2 * N)
        Wt = (a[:, None, :] + b[:, :, None]).astype(np.float32)
        Wt *= E
        WY = (Wt.reshape(B * N, M) @ Y32).reshape(B, N, 3).astype(np.float64)
        Ra = A[act]
        R_em, t_em = _procrustes_z(
            Wt.sum(axis=2).astype(np.float64), Wt.sum(axis=1).astype(np.float64), WY, Ra, Y
        )
        # over-relaxed EM: RELAX times the EM step in (yaw, placed centroid)
        Rc, tc, cc = R[act], t[act], c0[act]
        th0 = np.arctan2(Rc[:, 1, 0], Rc[:, 0, 0])
        dth = np.angle(np.exp(1j * (np.arctan2(R_em[:, 1, 0], R_em[:, 0, 0]) - th0)))
        p0 = np.einsum("bij,bj->bi", Rc, cc) + tc
        p1 = np.einsum("bij,bj->bi", R_em, cc) + t_em
        Rn = _rot_z(th0 + RELAX * dth)
        R[act] = Rn
        t[act] = p0 + RELAX * (p1 - p0) - np.einsum("bij,bj->bi", Rn, cc)
    return best_R, best_t, it


@dataclass(frozen=True)
class TableAlignment:
    """Rigid motion of the table plane placing a template on the current state, and its eta.

    The map is z -> R z + t, R (3, 3) a rotation about the world z axis, t (3,) metres.
    """

    R: np.ndarray
    t: np.ndarray
    eta: float  # similarity in [0, 1]: exp(min(fit_current, fit_template)), clipped
    fit_current: float  # l(Y | TX) - l(Y | Y), nats per point: the current state explained by the template
    fit_template: float  # l(TX | Y) - l(X | X), nats per point: the template explained by the current state
    sigma: float  # reference sigma, metres
    reversed: bool  # the template's node order was reversed to start the fit
    iterations: int

    @property
    def yaw(self) -> float:
        """Rotation about z, radians."""
        return float(math.atan2(self.R[1, 0], self.R[0, 0]))

    def apply(self, Z: np.ndarray) -> np.ndarray:
        """(K, 3): R z + t for Z (K, 3) metres."""
        Z = as_points("Z", Z, dims=(3,), min_points=0)
        return Z @ self.R.T + self.t


@dataclass(frozen=True, eq=False)
class TemplateSet:
    """Templates (S, N, 3) prepared once for repeated comparison against current states.

    Caches what does not depend on the current state: centred chains, lengths, self distances.
    """

    states: np.ndarray  # (S, N, 3) metres
    lengths: np.ndarray  # (S,) arc lengths, metres
    _centred: np.ndarray = field(repr=False)  # (S, N, 3) states minus their centroids
    _centroids: np.ndarray = field(repr=False)  # (S, 3)
    _self_d2: np.ndarray = field(repr=False)  # (S, N, N)

    @staticmethod
    def from_states(states: list[np.ndarray] | tuple[np.ndarray, ...] | np.ndarray) -> TemplateSet:
        arrs = [as_points(f"templates[{i}]", s, dims=(3,), min_points=2) for i, s in enumerate(states)]
        if not arrs:
            raise ValueError("at least one template is needed")
        n = arrs[0].shape[0]
        for i, a in enumerate(arrs):
            if a.shape[0] != n:
                raise ValueError(f"templates[{i}] has {a.shape[0]} nodes, templates[0] has {n}")
        A = np.stack(arrs)
        centroids = A.mean(axis=1)
        lengths = np.linalg.norm(np.diff(A, axis=1), axis=2).sum(axis=1)
        if np.any(lengths <= 0):
            raise ValueError(f"templates[{int(np.argmin(lengths))}] has zero length (all nodes coincide)")
        a2 = np.einsum("bnd,bnd->bn", A, A)
        d2 = np.maximum(a2[:, :, None] + a2[:, None, :] - 2.0 * A @ A.transpose(0, 2, 1), 0.0)
        return TemplateSet(A, lengths, A - centroids[:, None], centroids, d2)

    def extended(self, state: np.ndarray) -> TemplateSet:
        """A new set with ``state`` (N, 3) appended."""
        return TemplateSet.from_states([*self.states, state])

    @property
    def n_nodes(self) -> int:
        return self.states.shape[1]

    def __len__(self) -> int:
        return self.states.shape[0]

    def compare(
        self,
        current: np.ndarray,
        *,
        sigma_fraction: float = SIGMA_FRACTION,
        mu: float = MU,
        max_iter: int = MAX_ITER,
        tol: float = TOL,
    ) -> list[TableAlignment]:
        """Place every template on ``current`` (N, 3) metres; one TableAlignment per template."""
        Y_world = as_points("current", current, dims=(3,), min_points=2)
        if Y_world.shape[0] != self.n_nodes:
            raise ValueError(f"current has {Y_world.shape[0]} nodes, the templates have {self.n_nodes}")
        sigma_fraction = positive("sigma_fraction", sigma_fraction)
        mu = unit_interval("mu", mu)
        max_iter = positive_int("max_iter", max_iter)
        # work about the centroids (float32 search precision); translate back at the end
        y_mean = Y_world.mean(axis=0)
        Y = Y_world - y_mean
        L_t = float(np.linalg.norm(np.diff(Y, axis=0), axis=1).sum())
        if L_t <= 0:
            raise ValueError("current has zero length (all nodes coincide)")
        S, N = len(self), self.n_nodes
        M = N
        L = 0.5 * (self.lengths + L_t)
        sigma2 = (sigma_fraction * L) ** 2
        log_u = -3.0 * np.log(L)
        log_mu_u = math.log(mu) + log_u if mu > 0 else np.full(S, -np.inf)

        # start: ordered yaw Kabsch for both node orders, keep the closer one
        A2 = np.concatenate([self._centred, self._centred[:, ::-1]])
        ones = np.ones((2 * S, N))
        R, t = _procrustes_z(ones, ones, np.broadcast_to(Y, A2.shape), A2, Y)
        rms = np.einsum("bnd,bnd->b", *(2 * [A2 @ R.transpose(0, 2, 1) + t[:, None] - Y]))
        # the reversed order only when clearly closer: for a symmetric shape (a straight rope) both
        # fit, and the node order the tracker keeps is what tells the ends apart
        rev = rms[S:] < REVERSE_MARGIN**2 * rms[:S]
        pick = np.arange(S) + S * rev
        A, R, t = A2[pick], R[pick], t[pick]

        # search: relaxed EM on every other node first (a quarter of the work), then on all nodes
        it = 0
        if N >= 2 * COARSE_MIN_NODES and max_iter > FINE_ITER:
            R, t, it = _search(A[:, ::2], Y[::2], R, t, sigma2, log_mu_u, mu, max_iter - FINE_ITER, tol)
        R, t, it_f = _search(A, Y, R, t, sigma2, log_mu_u, mu, min(max_iter, FINE_ITER), tol)
        it += it_f
        _, _, lp_t, lp_s = _estep(A, R, t, Y, _consts(sigma2, log_mu_u, mu, N, M), np.float64)

        y2 = np.einsum("md,md->m", Y, Y)
        dyy = np.broadcast_to(_sq_dists(Y[None], Y, y2)[0], (S, N, N))
        fit_current = lp_t.mean(axis=1) - _self_loglik(dyy, sigma2, log_u, mu)
        fit_template = lp_s.mean(axis=1) - _self_loglik(self._self_d2, sigma2, log_u, mu)
        eta = np.clip(np.exp(np.minimum(fit_current, fit_template)), 0.0, 1.0)
        t = t + y_mean - np.einsum("bij,bj->bi", R, self._centroids)  # world: y = R x + t
        return [
            TableAlignment(
                R[s],
                t[s],
                float(eta[s]),
                float(fit_current[s]),
                float(fit_template[s]),
                float(math.sqrt(sigma2[s])),
                bool(rev[s]),
                it,
            )
            for s in range(S)
        ]


def align_on_table(template: np.ndarray, current: np.ndarray, **kwargs: float) -> TableAlignment:
    """Place ``template`` (N, 3) on ``current`` (N, 3), metres: see the module docstring.

    Keywords: sigma_fraction, mu, max_iter, tol (defaults ``SIGMA_FRACTION``, ``MU``, ...).
    """
    X, Y = _check_pair(template, current)
    return TemplateSet.from_states([X]).compare(Y, **kwargs)[0]


def similarity(template: np.ndarray, current: np.ndarray, **kwargs: float) -> float:
    """eta of eq. (11) in [0, 1] for rope states ``template`` and ``current`` (N, 3), metres.

    1 for identical states, the same wherever and however the pair lies on the table (rotation
    about z, translation), 0.8 at an RMS shape difference of 3 % of the rope length, symmetric in
    its arguments up to the placement search. See the module docstring for how Q is fixed.
    Keywords as :func:`align_on_table`.
    """
    return align_on_table(template, current, **kwargs).eta


@dataclass(frozen=True, eq=False)
class TableRegistration:
    """A table-plane rigid stage followed by nonrigid CPD: z -> v(R z + t), world units.

    ``nonrigid`` registers the placed template (R X + t) to the current state; ``transform`` and
    ``jacobian`` are of the whole composed map, so a rigid motion of the table plane carries
    poses exactly (the nonrigid stage then stays at the identity).
    """

    R: np.ndarray  # (3, 3) rotation about z
    t: np.ndarray  # (3,) metres
    nonrigid: Registration

    @property
    def points(self) -> np.ndarray:
        """(N, 3) the template carried onto the current state, metres."""
        return self.nonrigid.points

    @property
    def sigma2(self) -> float:
        """Final sigma^2 of the nonrigid stage, metres squared."""
        return self.nonrigid.sigma2

    def transform(self, Z: np.ndarray) -> np.ndarray:
        """(K, 3) world points: the composed map at Z (K, 3) world points."""
        Z = as_points("Z", Z, dims=(3,), min_points=0)
        return self.nonrigid.transform(Z @ self.R.T + self.t)

    def jacobian(self, Z: np.ndarray) -> np.ndarray:
        """(K, 3, 3) Jacobian of the composed map at Z (K, 3)."""
        Z = as_points("Z", Z, dims=(3,), min_points=0)
        return self.nonrigid.jacobian(Z @ self.R.T + self.t) @ self.R


def register_on_table(
    template: np.ndarray,
    current: np.ndarray,
    alignment: TableAlignment | None = None,
    *,
    beta: float = 2.0,
    lam: float = 3.0,
    mu: float = 0.1,
    max_iter: int = 150,
    tol: float = 1e-5,
) -> TableRegistration:
    """Register ``template`` (N, 3) onto ``current`` (N, 3): table-plane rigid, then nonrigid CPD.

    The nonrigid stage (``ropecpd.register`` with normalize="shared", the current state's centring
    and scale for both sets) starts from the aligned template and from sigma^2 = the alignment's
    reference sigma^2, not from the all-pairs default, so it neither pulls the ends in nor shrinks
    rotations. ``alignment`` defaults to :func:`align_on_table`.
    """
    X, Y = _check_pair(template, current)
    if alignment is None:
        alignment = align_on_table(X, Y)
    placed = X @ alignment.R.T + alignment.t
    reg = register(
        placed,
        Y,
        beta=beta,
        lam=lam,
        mu=mu,
        max_iter=max_iter,
        tol=tol,
        normalize="shared",
        sigma2=alignment.sigma**2,
    )
    return TableRegistration(alignment.R.copy(), alignment.t.copy(), reg)
