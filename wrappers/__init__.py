"""Safety filters over any policy's actions (installed as ``maicbf_env.wrappers``)."""

from .icbf_wrapper import ICBFSafetyWrapper
from .safety_filter import FilterConfig, SafetyFilter, project_halfspace_box

__all__ = ["ICBFSafetyWrapper", "SafetyFilter", "FilterConfig", "project_halfspace_box"]
