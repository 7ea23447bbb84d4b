"""The native TorchRL env over vector_env: specs, a collector, partial resets, the filter."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl", reason="needs the torchrl extra: pip install -e '.[torchrl]'")

try:  # torchrl >= 0.15 names it Collector
    from torchrl.collectors import Collector as SyncDataCollector
except ImportError:
    from torchrl.collectors import SyncDataCollector
from torchrl.envs.utils import check_env_specs

from maicbf_env.torchrl_env import MAICBFTorchRLEnv


def test_specs_and_rollout():
    env = MAICBFTorchRLEnv(num_envs=4, n_agents=3, world="maze", max_steps=10)
    check_env_specs(env, seed=0)
    td = env.rollout(12, break_when_any_done=False)  # crosses the 10-step end: TorchRL resets the scenes
    assert td["agents", "observation"].shape[:3] == (4, 12, 3)
    assert td["next", "agents", "reward"].shape == (4, 12, 3, 1)
    assert td["next", "done"][:, 9].all() and not td["next", "done"][:, 10].any()


def test_collector_and_filter():
    env = MAICBFTorchRLEnv(num_envs=8, n_agents=4, world="maze", max_steps=20, safety="mpc-icbf")
    collector = SyncDataCollector(env, policy=None, frames_per_batch=8 * 25, total_frames=8 * 50)
    frames = 0
    for batch in collector:
        frames += batch.numel()
        info = batch["next", "agents", "info"]
        assert not info["collision_agent"].any() and not info["input_violation"].any()
    collector.shutdown()
    assert frames == 8 * 50


def test_seeding_matches_vector_env():
    import maicbf_env

    env = MAICBFTorchRLEnv(num_envs=2, n_agents=3, world="maze", max_steps=10)
    env.set_seed(7)
    td = env.reset()
    ref, _ = maicbf_env.vector_env(2, n_agents=3, world="maze", max_steps=10).reset(seed=7)
    assert np.array_equal(td["agents", "observation"].numpy(), ref)
