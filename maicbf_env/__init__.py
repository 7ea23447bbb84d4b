"""maicbf_env: a fast PettingZoo environment for safe multi-agent quadrotor control (MA-ICBF).

import maicbf_env
env = maicbf_env.parallel_env(n_agents=256)          # PettingZoo ParallelEnv
aec = maicbf_env.env(n_agents=16)                     # the AEC version
swarm = env.unwrapped.swarm                           # batched core: swarm.step(actions (N, m))
venv = maicbf_env.vector_env(num_envs=256, n_agents=8)  # 256 scenes in one array step (E, N, ...)
maicbf_env.policies, maicbf_env.runner                # loaded on first use (no torch imported)
"""

from .dynamics import DoubleIntegratorModel, LinearModel, QuadrotorModel, make_model
from .env import MAICBFParallelEnv, env, parallel_env, raw_env
from .swarm import StepResult, Swarm, SwarmConfig
from .vector_env import MAICBFVectorEnv, VectorSwarm, vector_env

__version__ = "0.3.0"

# submodules reachable as attributes after a bare ``import maicbf_env``, imported on first use: they
# stay cheap (``policies`` imports torch only when a learned method is asked for)
_LAZY_SUBMODULES = ("policies", "runner", "wrappers", "metrics", "render", "obs", "worlds", "utils", "cli")


def __getattr__(name: str):
    if name in _LAZY_SUBMODULES:
        import importlib

        module = importlib.import_module(f"{__name__}.{name}")
        globals()[name] = module
        return module
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY_SUBMODULES))


def _register() -> None:
    """Register with PettingZoo's registry where the installed version has one (>= 1.25)."""
    try:
        from pettingzoo import register
    except ImportError:  # older PettingZoo: no registry
        return
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        register("parallel", "maicbf/Swarm-v0", entry_point="maicbf_env.env:parallel_env")
        register("aec", "maicbf/Swarm-v0", entry_point="maicbf_env.env:env")


_register()

__all__ = [
    "parallel_env",
    "vector_env",
    "env",
    "raw_env",
    "MAICBFVectorEnv",
    "VectorSwarm",
    "MAICBFParallelEnv",
    "Swarm",
    "SwarmConfig",
    "StepResult",
    "LinearModel",
    "QuadrotorModel",
    "DoubleIntegratorModel",
    "make_model",
    "__version__",
]
