"""Consensus-based auction, two drones per target (paper Sec. II-C, Algorithm 1).

Distributed, simulated honestly: every drone i keeps its *own* view of the task matrix X_i
(here one column per drone g: the target g claims and its bid), hears only neighbours within
r1, sees only targets within r2, and merges neighbour views asynchronously (drones act one at a
time in a seeded random order each round, reading whatever their neighbours hold right then).

Choices where Algorithm 1 is silent (all documented in the README):

* Versioned columns. With a binary X and element-wise max (line 3), a release (line 5) is undone
  by the next merge, because the neighbours still hold the old 1. Each column g therefore carries
  a version that only drone g increments; the merge takes, per column, the copy with the highest
  version (max-consensus on versions). With no releases this is exactly line 3.
* Who releases. When more than two drones hold j*, two stay: first those that see no other
  target short of two (they have nowhere useful to go), then the highest bidders. The others
  release. Every drone computes this from its own view.
* Which h. Line 4 asks for a visible target h held by at most two drones. A target with fewer
  than two is taken first. A target with exactly two is taken only when one of its holders can
  pass the vacancy on towards a target short of two: each drone computes, from its own view,
  the fewest such moves from every target (Bellman-Ford over targets) and goes down that chain.
* Spares. When N > 2M, an over-served drone with nowhere useful to go stands down (no target);
  it bids again only where a chain to a short target starts. For these chains drones also share
  which targets they see (one boolean row per column of X_i).

Termination: a full round in which no drone's view changes (a distributed fixed point), or
`max_rounds`, in which case `converged` is False. Never an exception on odd inputs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from groundstation.errors import ConfigError

NO_TARGET = -1


@dataclass(frozen=True)
class CbaaParams:
    comm_radius_m: float  # r1
    sensing_radius_m: float  # r2
    eps_tilde: float = 1.5  # reward adjustment, must be > 1 (line 6)
    max_rounds: int = 500

    def __post_init__(self) -> None:
        if not (np.isfinite(self.comm_radius_m) and self.comm_radius_m > 0):
            raise ConfigError(
                "comm_radius_m", f"must be a positive number, got {self.comm_radius_m}"
            )
        if not (np.isfinite(self.sensing_radius_m) and self.sensing_radius_m > 0):
            raise ConfigError(
                "sensing_radius_m", f"must be a positive number, got {self.sensing_radius_m}"
            )
        if not (np.isfinite(self.eps_tilde) and self.eps_tilde > 1):
            raise ConfigError("eps_tilde", f"must be > 1 (paper Sec. II-C), got {self.eps_tilde}")
        if self.max_rounds < 1:
            raise ConfigError("max_rounds", f"must be >= 1, got {self.max_rounds}")


@dataclass
class CbaaResult:
    drone_target: np.ndarray  # (N,) target index each drone ends on, NO_TARGET if none
    rounds: int  # iterations until the fixed point (or max_rounds)
    messages: int  # X_i copies sent drone-to-drone
    converged: bool  # reached a fixed point within max_rounds
    uncovered: list[int]  # targets left with fewer than two drones
    spares: list[int]  # drones without a target
    views: np.ndarray = field(repr=False)  # (N, N) claim of column g in drone i's view

    def pairs(self, n_targets: int) -> np.ndarray:
        """(M, 2) drone indices per target, sorted, NO_TARGET where missing."""
        out = np.full((n_targets, 2), NO_TARGET, dtype=int)
        for j in range(n_targets):
            holders = np.flatnonzero(self.drone_target == j)[:2]
            out[j, : len(holders)] = holders
        return out

    def task_matrix(self, drone: int, n_targets: int) -> np.ndarray:
        """X_i of the paper for one drone: (M, N) with x_{i,j,g} = 1 if g holds j in i's view."""
        x = np.zeros((n_targets, self.views.shape[1]), dtype=np.int8)
        g = np.flatnonzero(self.views[drone] >= 0)
        x[self.views[drone, g], g] = 1
        return x


def _neighbour_lists(positions: np.ndarray, r1: float) -> list[np.ndarray]:
    diff = positions[:, None, :] - positions[None, :, :]
    adjacent = np.einsum("ijk,ijk->ij", diff, diff) <= r1 * r1
    return [np.flatnonzero(row) for row in adjacent]


def cbaa_two_per_target(
    drone_positions: np.ndarray,
    ranges: np.ndarray,
    params: CbaaParams,
    rng: np.random.Generator,
) -> CbaaResult:
    """Assign two drones per target.

    drone_positions: (N, d) metres, for the communication graph (r1).
    ranges: (N, M) measured drone-to-target ranges in metres; NaN/inf or > r2 means not seen.
    """
    pos = np.asarray(drone_positions, dtype=float)
    d = np.asarray(ranges, dtype=float)
    n = pos.shape[0]
    m = d.shape[1] if d.ndim == 2 else 0
    if d.shape != (n, m):
        raise ConfigError("ranges", f"shape {d.shape} does not match {n} drones")
    if n == 0 or m == 0:
        return CbaaResult(
            np.full(n, NO_TARGET), 0, 0, True, list(range(m)), list(range(n)), np.full((n, n), -1)
        )

    # Drones with a non-finite position cannot take part: they hear and are heard by no one.
    pos_ok = np.all(np.isfinite(pos), axis=1)
    safe_pos = np.where(pos_ok[:, None], pos, 0.0)
    neighbours = _neighbour_lists(safe_pos, params.comm_radius_m)
    neighbours = [nb[pos_ok[nb]] if pos_ok[i] else np.array([i]) for i, nb in enumerate(neighbours)]

    seen_own = np.isfinite(d) & (d <= params.sensing_radius_m) & (d > 0) & pos_ok[:, None]
    reward1 = np.where(seen_own, 1.0 / np.where(seen_own, d, 1.0), -np.inf)  # c_{i,j,1} = 1/d

    # Per-drone views: column g as seen by drone i.
    claim = np.full((n, n), NO_TARGET, dtype=int)
    bid = np.zeros((n, n))
    version = np.full((n, n), -1, dtype=int)
    seen_view = np.zeros((n, n, m), dtype=bool)
    idx = np.arange(n)
    seen_view[idx, idx] = seen_own
    version[idx, idx] = 0
    reward2 = np.zeros((n, m))  # c_{i,j,2}(tau), starts at zero
    spare = np.zeros(n, dtype=bool)
    cols = np.arange(n)

    def scores(i: int) -> np.ndarray:
        return reward1[i] + reward2[i]  # c_{i,j}(tau) = c_{i,j,1} + c_{i,j,2}(tau)

    def set_own(i: int, target: int, value: float) -> None:
        claim[i, i] = target
        bid[i, i] = value
        version[i, i] += 1

    rounds = 0
    messages = 0
    converged = False
    while rounds < params.max_rounds:
        rounds += 1
        changed = False
        for i in rng.permutation(n):
            own_seen = seen_own[i]
            # Auction: a drone whose own column is empty picks j* = argmax_j c_{i,j}. A spare
            # bids only where it is useful (see _useful_target).
            if claim[i, i] == NO_TARGET and own_seen.any():
                c = scores(i)
                j_star = _useful_target(i, NO_TARGET, claim, version, seen_view, c, m)
                if not spare[i]:
                    j_star = int(np.argmax(c))
                if j_star != NO_TARGET:
                    set_own(i, j_star, float(c[j_star]))
                    spare[i] = False
                    changed = True

            # Consensus, lines 1-3: per column, keep the freshest copy among i and its neighbours.
            nb = neighbours[i]
            messages += len(nb) - 1
            best = nb[np.argmax(version[nb], axis=0)]
            fresher = version[best, cols] > version[i]
            if fresher.any():
                g = cols[fresher]
                src = best[fresher]
                claim[i, g] = claim[src, g]
                bid[i, g] = bid[src, g]
                version[i, g] = version[src, g]
                seen_view[i, g] = seen_view[src, g]
                changed = True

            # Release and reward adjustment, lines 4-6.
            j_star = claim[i, i]
            if j_star == NO_TARGET:
                continue
            counts = _counts(claim[i], m)
            view_seen = seen_view[i] & (version[i] >= 0)[:, None]
            if counts[j_star] <= 2 or _keeps_place(i, j_star, claim[i], bid[i], view_seen, counts):
                continue
            c = scores(i)
            h = _useful_target(i, j_star, claim, version, seen_view, c, m)
            if h == NO_TARGET:
                set_own(i, NO_TARGET, 0.0)  # nothing useful to move to: stand down as a spare
                spare[i] = True
                changed = True
                continue
            set_own(i, NO_TARGET, 0.0)  # line 5
            reward2[i, h] = params.eps_tilde * (c[j_star] - c[h])  # line 6
            changed = True
        if not changed:
            converged = True
            break

    drone_target = claim[idx, idx].copy()
    counts = _counts(drone_target, m)
    return CbaaResult(
        drone_target=drone_target,
        rounds=rounds,
        messages=messages,
        converged=converged,
        uncovered=[int(j) for j in np.flatnonzero(counts < 2)],
        spares=[int(i) for i in np.flatnonzero(drone_target == NO_TARGET)],
        views=claim,
    )


def _chain_distance(claims: np.ndarray, seen: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Hops from each target to one short of two drones, through drones that could move.

    dist[t] = 0 when t is held by fewer than two and someone sees it; otherwise one more than
    the best target a holder of t could move on to. Bellman-Ford over M targets, from one view.
    """
    m = counts.shape[0]
    observable = seen.any(axis=0)
    dist = np.where((counts < 2) & observable, 0.0, np.inf)
    holders = np.flatnonzero(claims >= 0)
    if holders.size == 0:
        return dist
    held = claims[holders]
    own = np.zeros((holders.size, m), dtype=bool)
    own[np.arange(holders.size), held] = True
    options = seen[holders] & ~own
    for _ in range(m):
        reach = np.min(np.where(options, dist[None, :], np.inf), axis=1)
        new = dist.copy()
        np.minimum.at(new, held, 1.0 + reach)
        if np.array_equal(new, dist):
            break
        dist = new
    return dist


def _useful_target(
    i: int,
    current: int,
    claim: np.ndarray,
    version: np.ndarray,
    seen_view: np.ndarray,
    c: np.ndarray,
    m: int,
) -> int:
    """The target h of lines 4-6 for drone i, or NO_TARGET.

    The visible target closest (in moves) to one short of two: a short target itself when i
    sees one, else a full one whose holder can pass the vacancy on. Best score breaks ties.
    """
    counts = _counts(claim[i], m)
    known = version[i] >= 0
    seen = seen_view[i] & known[:, None]
    dist = _chain_distance(claim[i], seen, counts)
    visible = np.isfinite(c)
    if current != NO_TARGET:
        visible[current] = False
    cand = np.where(visible, dist, np.inf)
    if not np.isfinite(cand).any():
        return NO_TARGET
    best = np.flatnonzero(cand == cand.min())
    return int(best[np.argmax(c[best])])


def _counts(claims: np.ndarray, m: int) -> np.ndarray:
    held = claims[claims >= 0]
    return np.bincount(held, minlength=m)


def _keeps_place(
    i: int,
    target: int,
    claims: np.ndarray,
    bids: np.ndarray,
    seen: np.ndarray,
    counts: np.ndarray,
) -> bool:
    """Whether drone i is one of the two holders of an over-served target that stay.

    Holders that could pass a vacancy on fastest (fewest moves to a short target) leave first;
    those with nowhere useful to go stay, then the highest bids; the lower index breaks ties.
    Every drone computes this from its own view.
    """
    holders = np.flatnonzero(claims == target)
    dist = _chain_distance(claims, seen, counts)
    options = seen[holders].copy()
    options[:, target] = False
    reach = np.min(np.where(options, dist[None, :], np.inf), axis=1)
    order = holders[np.lexsort((holders, -bids[holders], -reach))]
    return bool(i in order[:2])
