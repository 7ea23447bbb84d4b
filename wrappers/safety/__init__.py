"""The batched MPC-ICBF safety filter (installed as ``maicbf_env.wrappers.safety``).

Modules, each readable alone:

* ``protocols``: ``FilterModel`` / ``FilterWorld``, what the filter needs from a model and a world;
* ``plan``: the backup plan at its sample steps and the margins between samples;
* ``rows``: the constraint rows for agent pairs and walls, the brake rule, the trust region
  (``ConstraintBuilder``, one code path over the backend's sections);
* ``solvers``: the batched closed form (``project_halfspace_box``, the aggregated SQP) and the exact QPs;
* ``momentum``: deadlock momentum;
* ``backends``: ``make_backend``: ``NumpyBackend`` (``numpy_backend``) or ``NumbaBackend``
  (``numba_backend``, on the compiled kernels of ``kernels``), chosen once per filter;
* ``filter``: ``SafetyFilter``, which runs one step through the above;
* ``config``: ``FilterConfig`` and ``REPORT_KEYS``; ``numerics``: small dense kernels.
"""

from .config import REPORT_KEYS, FilterConfig
from .filter import SafetyFilter
from .plan import default_samples
from .protocols import FilterModel, FilterWorld
from .solvers import project_halfspace_box, solve_qp_exact

__all__ = [
    "SafetyFilter",
    "FilterConfig",
    "REPORT_KEYS",
    "FilterModel",
    "FilterWorld",
    "project_halfspace_box",
    "solve_qp_exact",
    "default_samples",
]
