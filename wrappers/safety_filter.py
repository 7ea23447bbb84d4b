"""Compatibility module: the safety filter lives in the ``safety`` package (``maicbf_env.wrappers.safety``)."""

from .safety import (
    REPORT_KEYS,
    FilterConfig,
    FilterModel,
    FilterWorld,
    SafetyFilter,
    default_samples,
    project_halfspace_box,
    solve_qp_exact,
)

__all__ = [
    "FilterConfig",
    "SafetyFilter",
    "REPORT_KEYS",
    "FilterModel",
    "FilterWorld",
    "project_halfspace_box",
    "default_samples",
    "solve_qp_exact",
]
