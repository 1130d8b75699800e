"""``auto``, the default backend: whichever exact backend is fastest at the problem's size.

``ssp`` below :data:`PD_FROM` regions (fastest at 16 regions
under ``vmap``, exact on the real cities' problems), ``pd`` from there on (faster than ``ssp``
and HiGHS from 32 regions, and exact with a certificate on every instance where ``ssp``'s
fixed budget leaves some to the repair step).  Measured: ``benchmarks/RESULTS.md`` §1b.  The
choice depends on the static shape only, so it costs nothing at run time.
"""

from __future__ import annotations

from amodjax.solvers import primal_dual, ssp
from amodjax.solvers.registry import RebalancingSolver, register

PD_FROM = 32  # regions; at N = 32 pd is already faster than ssp (RESULTS §1b)


@register("auto")
def solve(idle, desired, cost, mask, key, solver: RebalancingSolver):
    """``ssp`` or ``pd`` by the number of regions (``solver``'s options go to the chosen one)."""
    small = idle.shape[0] < PD_FROM
    return (ssp.solve if small else primal_dual.solve)(idle, desired, cost, mask, key, solver)
