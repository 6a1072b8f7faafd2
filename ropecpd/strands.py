"""A rope's order through its own crossings, found in one cloud: the least bending path.

Where a rope crosses itself, the tree :func:`ropecpd.initialize.find_chain` spans its points
cannot follow it: a tree has no cycles, and a rope that crosses itself goes through the same
place twice (seen from above, the lower strand is hidden under the upper one and its two sides
touch the upper strand's edges). The longest path of the tree then turns off at a crossing or
leaves a loop out. As mBEST does on a skeleton image, this module splits the rope's skeleton
into branches where they meet and joins them again the way a rope goes through a crossing, on
the strand that bends least:

1. the skeleton: the points' centroids in cubes a rope width across (a band one or two cubes
   wide), spanned by their Euclidean minimum spanning tree; leaf branches shorter than
   ``SPUR`` cube widths (the rope's thickness) are pruned, repeatedly;
2. branches: the tree's paths between its leaves and junctions (vertices of three or more
   edges); junctions joined by a branch shorter than ``SPUR`` widths are one crossing, and
   the branch between them is dropped;
3. each branch end has a position and an outward tangent (over ``TANGENT`` widths of it, past
   the junction); two ends of different branches within ``GAP`` widths may be joined, at the
   cost of the turn the rope takes there (between the two tangents, and between each tangent
   and the gap where the ends lie apart: a lower strand's two sides across an upper one) plus
   the gap's width;
4. the links are taken cheapest first, each end once and never closing a cycle (Kruskal's rule
   on branches), those turning by more than ``MAX_TURN`` only after the others (but two ends
   side by side where the skeleton cut a tight loop's tip, ``HAIRPIN``, are a bend), until one
   chain remains; its two free ends are the rope's ends.

The result is the ordered polyline of skeleton vertices, for :func:`ropecpd.initialize.find_chain`
to parametrise the points along (a point near two far-apart places of it, beside a crossing, is
left out).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse
from scipy.spatial import cKDTree

__all__ = ["least_bending_path"]

SPUR = 1.5
"""Leaf branches shorter than this many cube widths (the rope's thickness) are pruned, and two
junctions this close along the tree are one crossing: the tree of a band one or two cubes wide
grows side branches of one or two cubes, and a crossing's junctions lie one cube or two apart
(the lower strand's sides on either edge of the upper one)."""

BAND = 1.0
"""A leaf branch whose tip lies farther than this many cube widths from the rest of the tree
sticks out of the rope's band, and is not pruned however short (a rope's end just past a
crossing); a spur of the rope's thickness ends inside the band, a cube or so from it."""

TANGENT = 3.0
"""A branch end's tangent is taken over this many cube widths of the branch (past the junction)."""

GAP = 4.0
"""Two branch ends at most this many cube widths apart may be joined: a hidden lower strand's
two sides lie an upper strand's width apart (about a cube), more where the camera sees it
obliquely."""

MERGE = 3.0
"""Junctions joined by a branch shorter than this many cube widths are one crossing: where two
strands cross at a shallow angle they run together over a rope width / sin(angle) (6 cm at 20
degrees on a 2 cm rope), and the skeleton has one branch there that the rope passes twice."""

MAX_TURN = math.radians(80.0)
"""Links turning the rope by more than this are taken only when no other joins the chains: the
wrong way through a crossing turns by the crossing's angle, the right way by little."""


def _adjacency(T: scipy.sparse.csr_matrix) -> list[set[int]]:
    T = T.tocsr()
    return [set(T.indices[T.indptr[i] : T.indptr[i + 1]].tolist()) for i in range(T.shape[0])]


def _walk(adj: list[set[int]], start: int, first: int) -> list[int]:
    """Vertices from ``start`` through ``first`` on to the next vertex whose degree is not 2."""
    path = [start, first]
    while len(adj[path[-1]]) == 2:
        a, b = adj[path[-1]]
        nxt = a if a != path[-2] else b
        if nxt == start:  # a cycle (not in a tree)
            break
        path.append(nxt)
    return path


def _length(V: np.ndarray, path: list[int]) -> float:
    return float(np.linalg.norm(np.diff(V[path], axis=0), axis=1).sum())


def _prune(
    V: np.ndarray, adj: list[set[int]], spur: float, band: float, cut_tips: frozenset[int] = frozenset()
) -> set[int]:
    """Cut leaf branches shorter than ``spur`` that end at a junction, until none is left; but
    not one that :func:`_tail` takes for a rope's end a little past a crossing (``band``: a cube
    width; inf: every short leaf branch is cut), unless its tip is in ``cut_tips``. Returns the
    tips of the short leaf branches kept as tails."""
    kept: set[int] = set()
    for _ in range(6):
        cut = False
        for leaf in [i for i, a in enumerate(adj) if len(a) == 1]:
            if len(adj[leaf]) != 1:
                continue
            path = _walk(adj, leaf, next(iter(adj[leaf])))
            end = path[-1]
            if len(adj[end]) < 3 or _length(V, path) >= spur:
                continue
            if leaf not in cut_tips and math.isfinite(band) and _tail(V, adj, path, band):
                kept.add(leaf)
                continue
            for u, v in zip(path[:-1], path[1:], strict=True):
                adj[u].discard(v)
                adj[v].discard(u)
            cut = True
        if not cut:
            break
    return {k for k in kept if len(adj[k]) == 1}


def _tail(V: np.ndarray, adj: list[set[int]], path: list[int], band: float) -> bool:
    """Whether the short leaf branch ``path`` (leaf first, its junction last) is a rope's end a
    little past a crossing rather than a spur of the rope's thickness: its tip lies farther than
    ``band`` (a cube width) from every edge of the tree outside it, and it goes on from another branch at
    the junction turning by less than ``SHARP`` (along the rope, as the lower strand past a
    shallow crossing leaves the upper one; a spur of the thickness leaves the rope across it)."""
    own = set(path[:-1])
    J = path[-1]
    out = V[path[0]] - V[J]
    n = float(np.linalg.norm(out))
    if n <= 0.0:
        return False
    out /= n
    A = np.array([(u, v) for u in range(len(V)) if u not in own for v in adj[u] if v not in own and u < v])
    if len(A) and _segment_distance(V[path[0]], V[A[:, 0]], V[A[:, 1]]) <= band:
        return False
    for first in adj[J]:
        if first in own:
            continue
        q = _walk(adj, J, first)
        t = _end_tangent(V, q, 0.0, TANGENT * band)  # that branch's way on past the junction
        if _angle(out, t) <= SHARP:
            return True
    return False


def _segment_distance(p: np.ndarray, A: np.ndarray, B: np.ndarray) -> float:
    """Distance of the point p (3,) to the nearest of the segments A[k] B[k] (K, 3)."""
    AB = B - A
    u = np.clip(((p - A) * AB).sum(axis=1) / np.maximum((AB * AB).sum(axis=1), 1e-18), 0.0, 1.0)
    return float(np.linalg.norm(A + u[:, None] * AB - p, axis=1).min())


def _branches(V: np.ndarray, adj: list[set[int]], spur: float) -> tuple[list[list[int]], np.ndarray]:
    """The tree's branches (vertex paths between vertices of degree other than 2) outside
    crossings, and the crossing each vertex belongs to (-1 for none): junctions joined by a
    branch shorter than ``spur`` are one crossing, that branch dropped."""
    special = [i for i, a in enumerate(adj) if a and len(a) != 2]
    seen: set[tuple[int, int]] = set()
    paths = []
    for u in special:
        for v in adj[u]:
            if (u, v) in seen:
                continue
            p = _walk(adj, u, v)
            seen.add((p[-1], p[-2]))
            seen.add((u, v))
            paths.append(p)
    parent = list(range(len(V)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    kept = []
    for p in paths:
        if len(adj[p[0]]) >= 3 and len(adj[p[-1]]) >= 3 and _length(V, p) < spur:
            parent[root(p[0])] = root(p[-1])
        else:
            kept.append(p)
    crossing = np.full(len(V), -1)
    for u in special:
        if len(adj[u]) >= 3:
            crossing[u] = root(u)
    return kept, crossing


def _turns(P: np.ndarray, reach: float) -> np.ndarray:
    """(K,) angle the polyline P (K, 3) turns by at each vertex, between the chords to the points
    ``reach`` before and after it along it (0 where it has not that much on either side)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    a = np.stack([np.interp(s - reach, s, P[:, d]) for d in range(3)], axis=1)
    b = np.stack([np.interp(s + reach, s, P[:, d]) for d in range(3)], axis=1)
    u, v = P - a, b - P
    nu, nv = np.linalg.norm(u, axis=1), np.linalg.norm(v, axis=1)
    ok = (s >= reach) & (s <= s[-1] - reach) & (nu > 0) & (nv > 0)
    cos = np.einsum("kd,kd->k", u, v) / np.maximum(nu * nv, 1e-300)
    return np.where(ok, np.arccos(np.clip(cos, -1.0, 1.0)), 0.0)


def _cut_sharp_turns(
    V: np.ndarray, branches: list[list[int]], crossing: np.ndarray, width: float
) -> tuple[list[list[int]], np.ndarray]:
    """Branches cut where they turn by more than ``SHARP`` (over ``TANGENT`` / 2 widths either
    side), each cut a crossing of its own, merged with crossings and cuts within ``MERGE`` widths
    in space: where two strands cross at a shallow angle with the lower one hidden, the tree
    may run from each strand into the other (two sharp turns facing each other) instead of
    through a junction. A sharp turn alone (a fold) is joined again as it was."""
    crossing = crossing.copy()
    out: list[list[int]] = []
    cuts: list[int] = []
    for p in branches:
        ang = _turns(V[p], 0.5 * TANGENT * width)
        at = [
            k
            for k in range(1, len(p) - 1)
            if ang[k] > SHARP and ang[k] >= ang[k - 1] and ang[k] >= ang[k + 1]
        ]
        lo = 0
        for k in at:
            out.append(p[lo : k + 1])
            cuts.append(p[k])
            crossing[p[k]] = p[k]
            lo = k
        out.append(p[lo:])
    if cuts:
        ids = np.flatnonzero(crossing >= 0)
        for c in cuts:
            d = np.linalg.norm(V[ids] - V[c], axis=1)
            for o in ids[(d < MERGE * width) & (crossing[ids] != crossing[c])]:
                old, new = crossing[o], crossing[c]
                crossing[crossing == old] = new
    return out, crossing


def _end_tangent(V: np.ndarray, path: list[int], skip: float, span: float) -> np.ndarray:
    """Unit tangent pointing out of the branch ``path`` at path[0], over the vertices from
    ``skip`` to ``skip + span`` along it (the principal axis, oriented outward)."""
    P = V[path]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    sel = (s >= min(skip, 0.5 * s[-1])) & (s <= skip + span)
    Q = P[sel] if sel.sum() >= 2 else P[: max(2, min(len(P), 4))]
    d = Q[0] - Q[-1]
    C = Q - Q.mean(axis=0)
    if len(Q) >= 3:
        _, _, vt = np.linalg.svd(C, full_matrices=False)
        axis = vt[0]
        d = axis if axis @ d >= 0 else -axis
    n = float(np.linalg.norm(d))
    return d / n if n > 0 else np.array([1.0, 0.0, 0.0])


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return math.acos(max(-1.0, min(1.0, float(a @ b))))


def _pairings(items: list[int]):
    """Every way of pairing up ``items`` (one left out when their number is odd): lists of pairs."""
    if len(items) < 2:
        yield []
        return
    if len(items) % 2 == 1:
        for k in range(len(items)):
            yield from _pairings(items[:k] + items[k + 1 :])
        return
    a, rest = items[0], items[1:]
    for k, b in enumerate(rest):
        for more in _pairings(rest[:k] + rest[k + 1 :]):
            yield [(a, b), *more]


class _Chains:
    """Union-find over branches, and the end each branch end is joined to."""

    def __init__(self, n_branches: int):
        self.parent = list(range(n_branches))
        self.partner = np.full(2 * n_branches, -1)
        self.joined = 0

    def root(self, b: int) -> int:
        while self.parent[b] != b:
            self.parent[b] = self.parent[self.parent[b]]
            b = self.parent[b]
        return b

    def can(self, pairs: list[tuple[int, int]]) -> bool:
        """Whether all of ``pairs`` (end, end) can be joined without a cycle or an end twice."""
        saved = list(self.parent)
        try:
            for i, j in pairs:
                if self.partner[i] != -1 or self.partner[j] != -1:
                    return False
                ri, rj = self.root(i // 2), self.root(j // 2)
                if ri == rj:
                    return False
                self.parent[ri] = rj
            return True
        finally:
            self.parent = saved

    def join(self, i: int, j: int) -> None:
        self.parent[self.root(i // 2)] = self.root(j // 2)
        self.partner[i], self.partner[j] = j, i
        self.joined += 1


SHARP = math.radians(60.0)
"""A branch turning by more than this over a few widths is cut there and its two sides paired
again at that place with whatever lies near (a crossing the tree went round)."""

STUB = 3.0
"""A leaf branch shorter than this many cube widths, left unpaired at its crossing, is dropped."""

HAIRPIN = 2.5
"""Two free branch ends at most this many cube widths apart, side by side and pointing the same
way, with skeleton beyond them, are the two sides of a tight loop's tip that the skeleton cut:
joined as a bend, not deferred as a turn of more than ``MAX_TURN`` (a loop a rope width or two
across turns by half a circle there)."""

SIDE_BY_SIDE = math.radians(45.0)
"""Two ends' tangents within this angle of each other point the same way."""

MAX_ENUMERATE = 8
"""A crossing with more branch ends than this has its pairing taken greedily, cheapest first."""


def least_bending_path(
    V: np.ndarray, T: scipy.sparse.csr_matrix, width: float, tails: bool = False
) -> np.ndarray | None:
    """Skeleton vertices of V (K, 3), metres, in their order along the rope, end to end, through
    the rope's crossings (module docstring); T: V's spanning tree (symmetric CSR), width: the cube
    width (about the rope's width). tails: short leaf branches that look like a rope's end just
    past a crossing (:func:`_tail`) are kept, not pruned. None when the tree, once pruned, is a
    single path (no crossing to go through: the tree's own longest path is the rope) or has no
    branch.

    A short leaf branch kept as a rope's end must be one: where the path found does not end at
    its tip (the path went on from the tip into other branches, as it does from a bump of the
    rope's thickness beside a crossing), it is pruned after all and the path found again."""
    cut: frozenset[int] = frozenset()
    band = BAND * width if tails else math.inf
    while True:
        adj = _adjacency(T)
        kept = _prune(V, adj, SPUR * width, band, cut)
        out = _least_bending(V, adj, width)
        if out is None or not kept:
            return None if out is None else V[out]
        inner = {k for k in kept if k not in (out[0], out[-1])}
        if not inner:
            return V[out]
        cut = cut | inner


def _least_bending(V: np.ndarray, adj: list[set[int]], width: float) -> np.ndarray | None:
    """Indices of V along the least bending path of the pruned tree ``adj``
    (:func:`least_bending_path`), or None."""
    branches, crossing = _branches(V, adj, MERGE * width)
    branches, crossing = _cut_sharp_turns(V, branches, crossing, width)
    nb = len(branches)
    if nb < 2 or (crossing < 0).all():
        return None
    # ends: 2 b is the start of branch b (its path[0]), 2 b + 1 its end
    pos, tan, at = [], [], []
    for p in branches:
        for q in (p, p[::-1]):
            pos.append(V[q[0]])
            at.append(int(crossing[q[0]]))
            tan.append(_end_tangent(V, q, width if crossing[q[0]] >= 0 else 0.0, TANGENT * width))
    pos, tan, at = np.asarray(pos), np.asarray(tan), np.asarray(at)

    def turn(i: int, j: int) -> float:
        """How far the rope turns going out of end i into end j (radians)."""
        c = pos[j] - pos[i]
        g = float(np.linalg.norm(c))
        straight = _angle(tan[i], -tan[j])
        if g <= 0.0:
            return straight
        u = c / g
        w = g / (g + width)
        return (1.0 - w) * straight + w * max(_angle(tan[i], u), _angle(u, -tan[j]))

    tip_tree = cKDTree(V)

    def hairpin(i: int, j: int) -> float | None:
        """Where free ends i and j lie side by side, pointing the same way, at most ``HAIRPIN``
        widths apart, with skeleton vertices beyond them where a bend would join them (the
        tip of a tight loop, which the skeleton cut): how far they are from parallel (radians);
        else None."""
        c = pos[j] - pos[i]
        g = float(np.linalg.norm(c))
        if not (0.0 < g <= HAIRPIN * width):
            return None
        t = tan[i] + tan[j]
        n = float(np.linalg.norm(t))
        if n <= 0.0 or _angle(tan[i], tan[j]) > SIDE_BY_SIDE:
            return None
        t /= n
        if abs(float(c @ t)) > 0.7 * g:  # the gap within 45 degrees of square to them, or one leads
            return None
        tip = 0.5 * (pos[i] + pos[j]) + 0.5 * g * t
        if not tip_tree.query_ball_point(tip, 0.75 * width):
            return None
        return _angle(tan[i], tan[j])

    chains = _Chains(nb)
    # 1. at each crossing, the pairing of its ends that turns the rope least in all (mBEST)
    for cl in np.unique(at[at >= 0]):
        E = [int(e) for e in np.flatnonzero(at == cl)]
        if len(E) <= MAX_ENUMERATE:
            options = sorted(
                (sum(turn(i, j) for i, j in pr), pr)
                for pr in _pairings(E)
                if all(i // 2 != j // 2 for i, j in pr)
            )
            for _, pr in options:
                if chains.can(pr):
                    for i, j in pr:
                        chains.join(i, j)
                    break
        else:
            for _, i, j in sorted((turn(i, j), i, j) for i in E for j in E if i // 2 < j // 2):
                if chains.can([(i, j)]):
                    chains.join(i, j)
    # a short leaf branch whose end at a crossing was left out there is a spur of the rope's
    # width, or a rope end a little past a crossing: dropped (the points there stay in the fit)
    alive = np.ones(nb, bool)
    for e in np.flatnonzero((chains.partner < 0) & (at >= 0)):
        b = int(e) // 2
        if at[e ^ 1] < 0 and _length(V, branches[b]) < STUB * width:
            alive[b] = False
            chains.partner[[2 * b, 2 * b + 1]] = -2  # never joined
    need = int(alive.sum()) - 1
    # 2. ends left free (leaves: a hidden strand's sides, a rope end) joined cheapest first
    free = [int(e) for e in np.flatnonzero(chains.partner == -1)]
    links = []
    for a, i in enumerate(free):
        for j in free[a + 1 :]:
            g = float(np.linalg.norm(pos[j] - pos[i]))
            if i // 2 != j // 2 and g <= GAP * width:
                t = hairpin(i, j)
                if t is None:
                    t = turn(i, j)
                    links.append((t > MAX_TURN, t + 0.5 * g / (GAP * width), i, j))
                else:
                    links.append((False, t + 0.5 * g / (GAP * width), i, j))
    for *_, i, j in sorted(links):
        if chains.joined == need:
            break
        if chains.can([(i, j)]):
            chains.join(i, j)
    # 3. chains still apart (a gap wider than GAP): the nearest free ends of different chains
    while chains.joined < need:
        free = np.flatnonzero(chains.partner == -1)
        best = min(
            (
                (float(np.linalg.norm(pos[a] - pos[b])), int(a), int(b))
                for a in free
                for b in free
                if a < b and chains.root(a // 2) != chains.root(b // 2)
            ),
            default=None,
        )
        if best is None:
            return None
        chains.join(best[1], best[2])
    # walk the chain from a free end
    e = int(np.flatnonzero(chains.partner == -1)[0])
    out: list[int] = []
    for _ in range(need + 1):
        b = e // 2
        p = branches[b] if e % 2 == 0 else branches[b][::-1]
        out.extend(p[1:] if out and out[-1] == p[0] else p)
        e = int(chains.partner[e ^ 1])  # the far end of this branch, and what it is joined to
        if e < 0:
            break
    return np.asarray(out)
