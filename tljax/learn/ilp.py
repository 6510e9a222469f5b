"""The exact (Occam) learner: the smallest set of skeleton paths consistent with the labels.

"Smallest" is by total length ``Σ |s|``, the x-axis of the paper's Figure 4. The candidates are
all prefixes up to ``max_depth``; a binary ``z_s`` says whether ``s`` is in the MTA.

* Hard form (labels trusted): every negative trace excludes all its subsequences (those
  candidates are simply dropped) and every positive trace must contain a chosen path: a weighted
  set cover, ``min Σ |s| z_s  s.t.  Σ_{s ⊑ e} z_s >= 1`` for each positive ``e``.
* Soft form (noisy labels): one binary slack ``ξ_e`` per trace at cost ``error_cost``; a
  positive needs ``Σ_{s ⊑ e} z_s + ξ_e >= 1`` and a negative needs ``z_s <= ξ_e`` for each of its
  subsequences ``s`` (the tight, per-pair form; a big-M sum is weaker in the LP relaxation).

Solved with ``scipy.optimize.milp`` (HiGHS). It runs on the host, not under jit.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from scipy import optimize, sparse

DEFAULT_TIME_LIMIT_S = 60.0


@dataclasses.dataclass(frozen=True)
class ILPSolution:
    """Result of :func:`solve_occam_ilp`.

    Attributes:
        columns: int64[k], chosen prefix columns (indices into the node-value columns).
        optimal: whether HiGHS proved optimality (False on a time limit with a feasible point).
        soft: whether the soft (noisy) form was solved.
        objective: total path length plus ``error_cost`` times the misclassified traces.
        solve_s: wall-clock seconds in HiGHS.
        message: HiGHS's status message.
    """

    columns: np.ndarray
    optimal: bool
    soft: bool
    objective: float
    solve_s: float
    message: str


def solve_occam_ilp(
    node_values: np.ndarray,
    labels: np.ndarray,
    prefix_lengths: np.ndarray,
    *,
    soft: bool,
    error_cost: float = 2.0,
    time_limit_s: float = DEFAULT_TIME_LIMIT_S,
) -> ILPSolution:
    """Finds the minimum total-length set of prefixes consistent with the labels.

    Args:
        node_values: bool[N, P], whether prefix column ``s`` is a subsequence of trace ``e``.
        labels: bool[N].
        prefix_lengths: int[P], ``|s|``.
        soft: solve the soft form (a cost per misclassified trace) instead of the hard one.
        error_cost: cost of one misclassified trace in the soft form, in units of path length.
        time_limit_s: HiGHS time limit; the best feasible point found is returned.

    Returns:
        An :class:`ILPSolution`. In the hard form, an infeasible problem (contradictory labels,
        or a positive trace whose every subsequence occurs in some negative one) returns an empty
        ``columns`` with ``optimal=False`` and the message saying so; the caller may retry soft.
    """
    node_values = np.asarray(node_values, bool)
    labels = np.asarray(labels, bool)
    lengths = np.asarray(prefix_lengths, np.float64)
    positives = node_values[labels]
    negatives = node_values[~labels]
    # Only prefixes held by some positive trace can ever help; dropping the rest is exact.
    useful = positives.any(axis=0)
    if not soft:
        useful &= ~negatives.any(axis=0)
    candidates = np.flatnonzero(useful)
    num_z = candidates.size
    start = time.perf_counter()
    if not soft:
        cover = positives[:, candidates]
        if num_z == 0 or not cover.any(axis=1).all():
            return ILPSolution(
                columns=np.zeros((0,), np.int64), optimal=False, soft=False,
                objective=float("inf"), solve_s=time.perf_counter() - start,
                message="infeasible: some positive trace has no path that avoids every negative",
            )
        cover_matrix = sparse.csr_matrix(cover, dtype=np.float64)
        constraints = [optimize.LinearConstraint(cover_matrix, 1, np.inf)]
        cost = lengths[candidates]
        num_vars = num_z
    else:
        num_pos, num_neg = positives.shape[0], negatives.shape[0]
        num_vars = num_z + num_pos + num_neg
        cost = np.concatenate([lengths[candidates], np.full(num_pos + num_neg, error_cost)])
        # Positive rows: Σ z + ξ >= 1.
        pos_cover = sparse.csr_matrix(positives[:, candidates], dtype=np.float64)
        pos_slack = sparse.identity(num_pos, format="csr")
        pos_rows = sparse.hstack([pos_cover, pos_slack, sparse.csr_matrix((num_pos, num_neg))])
        # Negative pair rows: z_s - ξ_e <= 0 for each subsequence s of negative e.
        neg_trace, neg_cand = np.nonzero(negatives[:, candidates])
        num_pairs = neg_trace.size
        rows = np.repeat(np.arange(num_pairs), 2)
        cols = np.stack([neg_cand, num_z + num_pos + neg_trace], axis=1).reshape(-1)
        vals = np.tile([1.0, -1.0], num_pairs)
        neg_rows = sparse.csr_matrix((vals, (rows, cols)), shape=(num_pairs, num_vars))
        constraints = [
            optimize.LinearConstraint(pos_rows.tocsr(), 1, np.inf),
            optimize.LinearConstraint(neg_rows, -np.inf, 0),
        ]
    result = optimize.milp(
        cost,
        constraints=constraints,
        integrality=np.ones(num_vars),
        bounds=optimize.Bounds(0, 1),
        options={"time_limit": float(time_limit_s), "disp": False},
    )
    solve_s = time.perf_counter() - start
    if result.x is None:
        return ILPSolution(
            columns=np.zeros((0,), np.int64), optimal=False, soft=soft,
            objective=float("inf"), solve_s=solve_s, message=str(result.message),
        )
    chosen = candidates[np.round(result.x[:num_z]).astype(bool)]
    return ILPSolution(
        columns=chosen.astype(np.int64), optimal=bool(result.status == 0), soft=soft,
        objective=float(result.fun), solve_s=solve_s, message=str(result.message),
    )
