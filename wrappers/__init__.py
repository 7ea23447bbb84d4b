"""Safety filters over any policy's actions (installed as ``maicbf_env.wrappers``)."""

from .icbf_wrapper import ICBFSafetyWrapper
from .safety import REPORT_KEYS, FilterConfig, FilterModel, FilterWorld, SafetyFilter, project_halfspace_box

__all__ = [
    "ICBFSafetyWrapper",
    "SafetyFilter",
    "FilterConfig",
    "REPORT_KEYS",
    "FilterModel",
    "FilterWorld",
    "project_halfspace_box",
]
