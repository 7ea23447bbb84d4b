"""maicbf_env: a fast PettingZoo environment for safe multi-agent quadrotor control (MA-ICBF).

    import maicbf_env
    env = maicbf_env.parallel_env(n_agents=256)          # PettingZoo ParallelEnv
    aec = maicbf_env.env(n_agents=16)                     # the AEC version
    swarm = env.unwrapped.swarm                           # batched core: swarm.step(actions (N, m))
"""

from .dynamics import DoubleIntegratorModel, LinearModel, QuadrotorModel, make_model
from .env import MAICBFParallelEnv, env, parallel_env, raw_env
from .swarm import StepResult, Swarm, SwarmConfig

__version__ = "0.1.0"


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
    "parallel_env", "env", "raw_env", "MAICBFParallelEnv", "Swarm", "SwarmConfig", "StepResult",
    "LinearModel", "QuadrotorModel", "DoubleIntegratorModel", "make_model", "__version__",
]
