"""Exact reference solvers for the two per-step problems, on the host (HiGHS via SciPy).

Used as test oracles, by the NumPy reference simulator and, through ``jax.pure_callback``,
as the ``"highs"`` rebalancing backend.  Shapes: ``N`` regions.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog


def matching_lp(requests: np.ndarray, weight: np.ndarray, idle: np.ndarray) -> tuple[np.ndarray, float]:
    """Passenger matching LP (paper Eq. 2), solved exactly.

    max sum_ij x_ij w_ij  s.t.  0 <= x_ij <= requests_ij,  sum_j x_ij <= idle_i.

    Args:
      requests: (N, N) non-negative integer requests i -> j.
      weight:   (N, N) objective weight per served trip (price or profit).
      idle:     (N,) idle vehicles per origin.
    Returns:
      (served (N, N) float, objective).  Only arcs with positive weight are used.
    """
    requests = np.asarray(requests, np.float64)
    weight = np.asarray(weight, np.float64)
    n = requests.shape[0]
    use = (requests > 1e-9) & (weight > 0)
    ii, jj = np.nonzero(use)
    served = np.zeros((n, n))
    if ii.size == 0:
        return served, 0.0
    a = sp.csr_matrix((np.ones(ii.size), (ii, np.arange(ii.size))), shape=(n, ii.size))
    res = linprog(-weight[ii, jj], A_ub=a, b_ub=np.asarray(idle, np.float64),
                  bounds=np.stack([np.zeros(ii.size), requests[ii, jj]], 1), method="highs")
    if res.status != 0:
        raise RuntimeError(f"HiGHS failed on the matching LP: {res.message}")
    served[ii, jj] = res.x
    return served, float(-res.fun)


def rebalancing_lp(idle: np.ndarray, desired: np.ndarray, travel_time: np.ndarray) -> tuple[np.ndarray, float]:
    """Rebalancing LP (paper Eq. 3), solved exactly, with an integral optimal flow.

    min sum_{i != j} t_ij y_ij  s.t.  idle_i + sum_j (y_ji - y_ij) >= desired_i,
                                      sum_j y_ij <= idle_i,  y >= 0.

    The constraint matrix is totally unimodular, so every vertex is integral: the dual simplex
    (a vertex solution) is used, and in the unexpected case of a fractional answer the problem
    is re-solved as an integer program.

    Args:
      idle:        (N,) idle vehicles after matching.
      desired:     (N,) desired idle vehicles, ``sum(desired) <= sum(idle)``.
      travel_time: (N, N) rebalancing times (diagonal ignored).
    Returns:
      (flow (N, N) integral with zero diagonal, objective sum t_ij y_ij).
    """
    idle = np.asarray(idle, np.float64)
    desired = np.asarray(desired, np.float64)
    n = idle.shape[0]
    ii, jj = np.nonzero(~np.eye(n, dtype=bool))
    e = ii.size
    cols = np.arange(e)
    out = sp.csr_matrix((np.ones(e), (ii, cols)), shape=(n, e))
    inn = sp.csr_matrix((np.ones(e), (jj, cols)), shape=(n, e))
    # idle + in - out >= desired  <=>  out - in <= idle - desired
    a_ub = sp.vstack([out - inn, out]).tocsr()
    b_ub = np.concatenate([idle - desired, idle])
    c = np.asarray(travel_time, np.float64)[ii, jj]
    res = linprog(c, A_ub=a_ub, b_ub=b_ub, bounds=(0, None), method="highs-ds")
    if res.status == 0 and np.abs(res.x - np.round(res.x)).max(initial=0) > 1e-6:
        res = linprog(c, A_ub=a_ub, b_ub=b_ub, bounds=(0, None), method="highs", integrality=np.ones(e))
    if res.status != 0:
        raise RuntimeError(f"HiGHS failed on the rebalancing LP: {res.message}")
    flow = np.zeros((n, n))
    flow[ii, jj] = np.round(res.x)
    return flow, float(c @ flow[ii, jj])
