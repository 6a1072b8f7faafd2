"""Crossing diagrams of a rope and the knot invariants a judge needs (numpy only).

A rope state is an ordered chain X (N, 3), metres, z up. Seen from above (the plan view), two
segments that are not neighbours cross where their xy projections intersect; the strand with the
larger z there is on top. That is the rope's crossing diagram:

* :func:`crossings` lists the crossings of a chain (open, or closed into a loop), each with the
  two segments, where along them, which is on top, the height between the strands and the sign
  (the handedness of the crossing, +1 right-handed: looking from above, the upper strand turns
  counterclockwise onto the lower one's direction);
* :func:`gauss_code` is the sequence of crossings met walking the chain from node 0, each signed
  + where the walk passes over and - under; :func:`crossing_code` makes it independent of the
  chain's direction, the crossing sequence the planner compares (:func:`same_crossings`);
* :func:`closed` joins a rope's ends far away from the knot, above everything (the standard
  closure of an open knot: every arc that joins the two ends while passing over the whole rope is
  isotopic to every other, so the knot type does not depend on how it is drawn);
* :func:`pd_code` is the planar diagram code of a closed chain (KnotTheory's convention: per
  crossing [a, b, c, d], a the incoming under edge, then counterclockwise), which knot libraries
  read;
* :func:`alexander` is the Alexander polynomial of a closed chain's diagram, computed exactly
  from its Alexander matrix (one row per crossing: 1 - t at the over arc, t and -1 at the under
  arcs, by the Fox derivative of the crossing's Wirtinger relation), as integer coefficients
  normalised so that the lowest power is t^0 with a positive coefficient (as knot tables write
  it). Unknot 1, trefoil t^2 - t + 1, figure-eight t^2 - 3t + 1 (either mirror image);
* :func:`knot_type` names a rope's knot after the standard closure from its Alexander polynomial.

Positions in the diagram need no units beyond the chain's own; heights are in its units too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .checks import as_points

__all__ = [
    "Crossing",
    "crossings",
    "gauss_code",
    "crossing_angle",
    "crossing_code",
    "same_crossings",
    "closed",
    "pd_code",
    "alexander",
    "knot_type",
    "KNOTS",
]

KNOTS: dict[tuple[int, ...], str] = {
    (1,): "unknot",
    (1, -1, 1): "trefoil",
    (1, -3, 1): "figure-eight",
    (1, -1, 1, -1, 1): "cinquefoil",
    (2, -3, 2): "three-twist",
}
"""Alexander polynomials (coefficients from t^0 up) of the knots a rope task meets, by name."""


@dataclass(frozen=True)
class Crossing:
    """Segments ``i`` < ``j`` of a chain (segment k joins nodes k and k + 1) cross in plan view at
    ``s`` along segment i and ``t`` along segment j (each in [0, 1)); ``over`` is the segment on
    top (i or j); ``height`` how far apart the strands are there (z, the chain's units); ``sign``
    +1 for a right-handed crossing, -1 for a left-handed one; ``point`` (2,) where, in plan view."""

    i: int
    j: int
    s: float
    t: float
    over: int
    height: float
    sign: int
    point: tuple[float, float]

    @property
    def under(self) -> int:
        return self.j if self.over == self.i else self.i


def _segments(X: np.ndarray, loop: bool) -> tuple[np.ndarray, np.ndarray]:
    P = X if loop else X[:-1]
    Q = np.roll(X, -1, axis=0) if loop else X[1:]
    return P, Q


def crossings(nodes: np.ndarray, *, loop: bool = False) -> list[Crossing]:
    """The crossings of the chain ``nodes`` (N, 3) seen from above, ordered by (i, j).

    loop: the chain is closed (a segment joins node N - 1 back to node 0). Neighbouring segments
    never cross; segments with no length in plan view (vertical) cross nothing. Each crossing is
    counted once: a segment's parameter runs over [0, 1), so a crossing exactly at a node belongs
    to the segment that starts there.
    """
    X = as_points("nodes", nodes, dims=(3,), min_points=2)
    P, Q = _segments(X, loop)
    n = len(P)
    if n < 3:
        return []
    ii, jj = np.triu_indices(n, k=2)
    if loop:
        keep = ~((ii == 0) & (jj == n - 1))  # the first and last segments meet at node 0
        ii, jj = ii[keep], jj[keep]
    a, r = P[ii, :2], (Q - P)[ii, :2]
    c, u = P[jj, :2], (Q - P)[jj, :2]
    den = r[:, 0] * u[:, 1] - r[:, 1] * u[:, 0]
    w = c - a
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (w[:, 0] * u[:, 1] - w[:, 1] * u[:, 0]) / den
        t = (w[:, 0] * r[:, 1] - w[:, 1] * r[:, 0]) / den
    hit = (np.abs(den) > 1e-15) & (s >= 0.0) & (s < 1.0) & (t >= 0.0) & (t < 1.0)
    out = []
    for k in np.flatnonzero(hit):
        i, j = int(ii[k]), int(jj[k])
        zi = P[i, 2] + s[k] * (Q[i, 2] - P[i, 2])
        zj = P[j, 2] + t[k] * (Q[j, 2] - P[j, 2])
        over, under_dir, over_dir = (i, u[k], r[k]) if zi >= zj else (j, r[k], u[k])
        # right-handed: the over strand's direction is a quarter turn clockwise... by the usual
        # rule, sign = +1 when (under x over) points down, i.e. over crosses under from its left
        cross = under_dir[0] * over_dir[1] - under_dir[1] * over_dir[0]
        pt = a[k] + s[k] * r[k]
        out.append(
            Crossing(
                i=i,
                j=j,
                s=float(s[k]),
                t=float(t[k]),
                over=over,
                height=float(abs(zi - zj)),
                sign=-1 if cross > 0 else 1,
                point=(float(pt[0]), float(pt[1])),
            )
        )
    return out


def _passages(found: list[Crossing]) -> list[tuple[float, int, bool]]:
    """(position along the chain, crossing index, passes over) for every passage, in walking order."""
    p = []
    for k, c in enumerate(found):
        p.append((c.i + c.s, k, c.over == c.i))
        p.append((c.j + c.t, k, c.over == c.j))
    return sorted(p)


def gauss_code(nodes: np.ndarray, *, loop: bool = False) -> list[int]:
    """The crossings met walking the chain from node 0: +k (k from 1, numbered in the order first
    met) where the walk passes over crossing k, -k where it passes under. Empty: no crossing."""
    found = crossings(nodes, loop=loop)
    number: dict[int, int] = {}
    code = []
    for _, k, over in _passages(found):
        label = number.setdefault(k, len(number) + 1)
        code.append(label if over else -label)
    return code


def crossing_angle(nodes: np.ndarray, c: Crossing, span: int = 2) -> float:
    """The angle, radians in [0, pi / 2], at which the two strands of crossing ``c`` cross in plan
    view, each strand's direction taken over ``span`` nodes either side of its segment (a chord
    of a few nodes: one segment's direction is as noisy as its two nodes)."""
    X = np.asarray(nodes, dtype=np.float64)
    n = len(X) - 1

    def chord(k: int) -> np.ndarray:
        return X[min(k + 1 + span, n), :2] - X[max(k - span, 0), :2]

    a, b = chord(c.i), chord(c.j)
    cos = abs(float(a @ b)) / max(float(np.linalg.norm(a) * np.linalg.norm(b)), 1e-300)
    return float(np.arccos(min(cos, 1.0)))


def crossing_code(
    nodes: np.ndarray, min_height: float = 0.0, min_angle: float = 0.0
) -> tuple[tuple[int, int], ...]:
    """The rope's crossings as a value that does not depend on which end the chain starts from:
    walking from either end, each passage as (+k over crossing k, or -k under it; the crossing's
    handedness), crossings numbered in the order first met, and the smaller of the two walks.
    Two states whose strands cross in the same order with the same strand on top have the same
    code; a crossing the other way round (the same plan view) gives another: its strand on top
    changes and so does its handedness, which walking the chain the other way does not change.
    () for a rope that does not cross itself. min_height: crossings whose strands are less than
    this far apart in height are left out (strands lying side by side, seen crossing where a
    tracked chain wavers, are not one on the other); min_angle: so are crossings at a shallower
    plan-view angle than this, radians (:func:`crossing_angle`): strands side by side cross at a
    grazing angle where a chain wavers, a strand laid over another crosses it steeply."""
    X = as_points("nodes", nodes, dims=(3,), min_points=2)
    found = [
        c
        for c in crossings(X)
        if c.height >= min_height and (min_angle <= 0.0 or crossing_angle(X, c) >= min_angle)
    ]
    passages = _passages(found)

    def walk(order: list[tuple[float, int, bool]]) -> tuple[tuple[int, int], ...]:
        number: dict[int, int] = {}
        code = []
        for _, k, over in order:
            label = number.setdefault(k, len(number) + 1)
            code.append((label if over else -label, found[k].sign))
        return tuple(code)

    # from the other end: the same passages in the other order (walking both strands of a crossing
    # the other way leaves which is on top and its handedness as they are)
    return min(walk(passages), walk(passages[::-1]))


def same_crossings(a: np.ndarray, b: np.ndarray, min_height: float = 0.0) -> bool:
    """Whether two rope states (each (N, 3)) cross themselves the same way (:func:`crossing_code`)."""
    return crossing_code(a, min_height) == crossing_code(b, min_height)


def closed(nodes: np.ndarray, lift: float | None = None) -> np.ndarray:
    """The rope closed into a loop far from the knot: each end goes straight up to ``lift`` above
    the highest node (default the chain's plan-view extent), and the two are joined there. In plan
    view the joining arc passes over every strand between the ends; every arc that joins the ends
    above the whole rope gives the same knot (so it is the standard closure of the ends pulled
    far outside, when they point out of the knot). Returns (N + 2, 3): ``crossings(..., loop=True)``
    and :func:`pd_code` read it as a closed curve."""
    X = as_points("nodes", nodes, dims=(3,), min_points=2)
    extent = float(np.ptp(X[:, :2], axis=0).max())
    h = float(X[:, 2].max()) + (max(extent, 1e-9) if lift is None else lift)
    return np.vstack([X, [X[-1, 0], X[-1, 1], h], [X[0, 0], X[0, 1], h]])


def pd_code(loop_nodes: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Planar diagram code of the closed chain ``loop_nodes`` (K, 3) (e.g. from :func:`closed`):
    one (a, b, c, d) per crossing, edges numbered 1..2n along the chain from node 0, a the
    incoming under edge and b, c, d the others counterclockwise (KnotTheory's convention, which
    ``spherogram`` and ``knot_floer_homology`` read). Empty for a diagram without crossings."""
    found = crossings(loop_nodes, loop=True)
    passages = _passages(found)
    m = len(passages)
    edge_in: dict[tuple[int, bool], int] = {}
    for q, (_, k, over) in enumerate(passages):
        edge_in[(k, over)] = q + 1  # the edge arriving at passage q; the one leaving is q + 2 (mod m)
    out = []
    for k, c in enumerate(found):
        u_in, o_in = edge_in[(k, False)], edge_in[(k, True)]
        u_out, o_out = u_in % m + 1, o_in % m + 1
        # counterclockwise from the incoming under edge: the over strand's incoming side comes next
        # when the crossing is left-handed in this orientation (over crosses under from its right)
        if c.sign < 0:
            out.append((u_in, o_in, u_out, o_out))
        else:
            out.append((u_in, o_out, u_out, o_in))
    return out


def _alexander_matrix(pd: list[tuple[int, int, int, int]]) -> tuple[list[list[tuple[int, int]]], int]:
    """Rows of (c0, c1) coefficient pairs (entry c0 + c1 t) over the diagram's arcs, and their count.

    An arc runs from one under passage to the next; a crossing's over edges (b, d) lie on one arc.
    Crossing (a, b, c, d): the under strand leaves arc(a) and enters arc(c) beneath arc(b). Its
    Wirtinger relation is x_c = x_b^{+-1} x_a x_b^{-+1} (the sign from its handedness); the Fox
    derivatives, abelianised (x -> t), give the row: 1 - t at arc(b), t at arc(a), -1 at arc(c)
    for one handedness and t - 1, 1, -t for the other (the same row times a unit, so either
    handedness rule gives the polynomial up to +-t^k: the one chosen here is consistent).
    """
    n = len(pd)
    m = 2 * n
    under_out = {c for _, _, c, _ in pd}  # edges that start at an under passage
    arc_of: dict[int, int] = {}
    arc = 0
    start = min(under_out)
    e = start
    for _ in range(m):
        arc_of[e] = arc
        e = e % m + 1
        if e in under_out:
            arc = (arc + 1) % n
    rows = []
    for a, b, c, d in pd:
        row = [(0, 0)] * n
        positive = (d - b) % m == 1  # the over strand runs b -> d
        over, inc, out = arc_of[b], arc_of[a], arc_of[c]
        entries = (
            ((over, (1, -1)), (inc, (0, 1)), (out, (-1, 0)))
            if positive
            else (
                (over, (-1, 1)),
                (inc, (1, 0)),
                (out, (0, -1)),
            )
        )
        for col, (c0, c1) in entries:
            r0, r1 = row[col]
            row[col] = (r0 + c0, r1 + c1)
        rows.append(row)
    return rows, n


_PRIMES = (2_147_483_647, 2_147_483_629, 2_147_483_587)
"""Primes below 2^31 (products of two residues fit in int64): the polynomial is found modulo the
first two, rebuilt by the Chinese remainder theorem, and checked modulo the third."""


def _eliminate(A: np.ndarray, p: int) -> tuple[int, np.ndarray]:
    """Gaussian elimination of the int64 matrix A (n, n + k) modulo the prime p, in place: returns
    det(A[:, :n]) mod p and the reduced matrix (upper triangular, unit diagonal where invertible)."""
    n = A.shape[0]
    det = 1
    for k in range(n):
        nz = np.flatnonzero(A[k:, k])
        if len(nz) == 0:
            return 0, A
        r = k + int(nz[0])
        if r != k:
            A[[k, r]] = A[[r, k]]
            det = -det
        pivot = int(A[k, k])
        det = det * pivot % p
        A[k, k:] = A[k, k:] * pow(pivot, p - 2, p) % p
        f = A[:, k].copy()
        f[k] = 0
        A[:, k:] = (A[:, k:] - f[:, None] * A[k, k:][None, :] % p) % p
    return det % p, A


def _poly_mod(rows: list[list[tuple[int, int]]], size: int, p: int) -> np.ndarray:
    """Coefficients (size + 1,) mod p of det of the first minor of entries c0 + c1 t: evaluated at
    t = 0..size, then the Vandermonde system solved."""
    C0 = np.array([[c0 for c0, _ in r[:size]] for r in rows[:size]], dtype=np.int64)
    C1 = np.array([[c1 for _, c1 in r[:size]] for r in rows[:size]], dtype=np.int64)
    xs = np.arange(size + 1, dtype=np.int64)
    ys = [_eliminate((C0 + C1 * x) % p, p)[0] for x in xs]
    V = np.ones((size + 1, size + 2), dtype=np.int64)
    for k in range(1, size + 1):
        V[:, k] = V[:, k - 1] * xs % p
    V[:, -1] = ys
    _, V = _eliminate(V, p)
    return V[:, -1]


def alexander(loop_nodes: np.ndarray | list[tuple[int, int, int, int]]) -> tuple[int, ...]:
    """Alexander polynomial of a closed chain (K, 3), or of a PD code, as integer coefficients
    from t^0 up: normalised up to the units +-t^k of the invariant, so that the t^0 coefficient is
    positive (as knot tables write it). (1,) for a diagram without crossings.

    The determinant of the Alexander matrix's first minor, a polynomial of degree at most the
    minor's size, is evaluated exactly modulo two primes (``_PRIMES``), interpolated there, and
    rebuilt by the Chinese remainder theorem; a third prime checks it (``ArithmeticError`` if a
    coefficient were beyond +-2^61, which no rope's diagram comes near)."""
    pd = loop_nodes if isinstance(loop_nodes, list) else pd_code(loop_nodes)
    if not pd:
        return (1,)
    rows, n = _alexander_matrix(pd)
    size = n - 1  # delete the last row and column: any first minor will do
    if size == 0:
        return (1,)
    p1, p2, p3 = _PRIMES
    r1, r2, r3 = (_poly_mod(rows, size, q) for q in _PRIMES)
    inv = pow(p1, p2 - 2, p2)
    poly = []
    for a, b, c in zip(r1.tolist(), r2.tolist(), r3.tolist(), strict=True):
        v = a + p1 * ((b - a) * inv % p2)
        if v > p1 * p2 // 2:
            v -= p1 * p2
        if v % p3 != c:
            raise ArithmeticError("an Alexander coefficient beyond the range of the modular arithmetic")
        poly.append(v)
    while poly and poly[-1] == 0:
        poly.pop()
    while poly and poly[0] == 0:
        poly.pop(0)
    if not poly:
        return (0,)
    if poly[0] < 0:
        poly = [-p for p in poly]
    return tuple(poly)


def knot_type(nodes: np.ndarray) -> str:
    """The knot a rope (N, 3) ties once its ends are joined far from it (:func:`closed`), by its
    Alexander polynomial (:data:`KNOTS`); "other" for a polynomial not listed there. The
    polynomial cannot tell a knot from its mirror image."""
    return KNOTS.get(alexander(closed(nodes)), "other")
