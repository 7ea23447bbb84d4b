"""RLlib as a client: ``ParallelPettingZooEnv`` (RLlib's own PettingZoo adapter) and a shared-policy PPO
on RLlib's default (new) API stack, raw and through ``ICBFSafetyWrapper``.

Needs the ``rllib`` extra in its OWN environment: ``ray[rllib]`` pins ``gymnasium==1.2.2`` and so
downgrades the gymnasium the rest of the project is tested with (see docs/clients.md for the versions
that were run together).  Without ray[rllib] the whole file is skipped.
"""

import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("ray.rllib", reason="RLlib client tests need ray[rllib]: pip install -e '.[rllib]' in its own venv")

from ray import cloudpickle
from ray.rllib.callbacks.callbacks import RLlibCallback
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

import maicbf_env
from maicbf_env.wrappers import ICBFSafetyWrapper

N = 4
ENV_NAME = "maicbf_swarm"

# the env runners (other processes) cannot import this test module: ship its functions by value, as
# cloudpickle does by itself for code defined in a user's __main__ script
cloudpickle.register_pickle_by_value(sys.modules[__name__])


def env_creator(config):
    """What ``register_env`` gets: RLlib passes the ``env_config`` dict; ``safety`` picks the filter."""
    config = dict(config)
    safety = config.pop("safety", False)
    env = maicbf_env.parallel_env(**config)
    if safety:
        env = ICBFSafetyWrapper(env, **(safety if isinstance(safety, dict) else {}))
    return ParallelPettingZooEnv(env)


class SafetyMetrics(RLlibCallback):
    """Logs the safety infos (per-agent ``cost``, ``input_violation``, the filter's ``filter_triggered``)
    as RLlib metrics: RLlib keeps infos in the episodes but does not report them by itself."""

    KEYS = ("cost", "cost_input", "input_violation", "filter_triggered")

    def on_episode_step(self, *, episode, metrics_logger=None, **kwargs):
        infos = episode.get_infos(-1)
        for key in self.KEYS:
            vals = [float(i[key]) for i in infos.values() if key in i]
            if vals:
                metrics_logger.log_value(("safety", key), float(np.mean(vals)), reduce="mean")


@pytest.mark.parametrize("safe", [False, True], ids=["raw", "filtered"])
def test_parallel_pettingzoo_env_api(safe):
    env = env_creator({"n_agents": N, "world": "empty", "max_steps": 5, "safety": safe})
    assert set(env.possible_agents) == {f"agent_{i}" for i in range(N)}
    obs, infos = env.reset(seed=0)
    assert set(obs) == set(env.possible_agents)
    assert env.observation_space["agent_0"].contains(obs["agent_0"])
    assert "cost" in infos["agent_0"] and ("filter_triggered" in infos["agent_0"]) == safe
    big = {a: env.action_space[a].high for a in env.possible_agents}  # 3x the input limits
    for t in range(5):
        obs, rew, term, trunc, infos = env.step(big)
        assert set(rew) == set(env.possible_agents)
        assert all(bool(i["input_violation"]) != safe for i in infos.values())
    assert trunc["__all__"] and not term["__all__"]  # all agents truncated together at max_steps


def _ppo(safe: bool, iters: int = 2):
    import ray
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec
    from ray.tune.registry import register_env

    register_env(ENV_NAME, env_creator)
    config = (
        PPOConfig()
        .environment(ENV_NAME, env_config={"n_agents": N, "world": "empty", "max_steps": 25, "safety": safe})
        # one policy for every agent: parameter sharing
        .multi_agent(policies={"shared"}, policy_mapping_fn=lambda agent_id, episode, **kw: "shared")
        .rl_module(
            rl_module_spec=MultiRLModuleSpec(
                rl_module_specs={"shared": RLModuleSpec(model_config={"fcnet_hiddens": [32, 32]})}
            )
        )
        .env_runners(num_env_runners=1, num_envs_per_env_runner=1, rollout_fragment_length=50)
        .training(train_batch_size_per_learner=200, minibatch_size=100, num_epochs=1)
        .callbacks(SafetyMetrics)
        .debugging(seed=0)
    )
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        algo = config.build_algo()
        module = algo.get_module("shared")
        before = [p.detach().clone() for p in module.parameters()]
        results = [algo.train() for _ in range(iters)]
        changed = any(not torch.equal(a, b) for a, b in zip(before, algo.get_module("shared").parameters()))
        algo.stop()
    finally:
        ray.shutdown()
    return results, changed


@pytest.mark.slow
@pytest.mark.parametrize("safe", [False, True], ids=["raw", "filtered"])
def test_shared_policy_ppo_two_iterations(safe):
    torch.set_num_threads(1)
    results, changed = _ppo(safe)
    assert [r["training_iteration"] for r in results] == [1, 2]
    assert results[-1]["num_env_steps_sampled_lifetime"] >= 400
    assert changed, "PPO did not update the shared policy"
    runners = results[-1]["env_runners"]
    assert set(runners["num_agent_steps_sampled_lifetime"]) == {f"agent_{i}" for i in range(N)}
    assert runners["episode_len_mean"] == 25
    assert np.isfinite(runners["episode_return_mean"])
    assert "safety" in runners, sorted(runners)
    safety = runners["safety"]
    assert {"cost", "cost_input", "input_violation"} <= set(safety)
    assert ("filter_triggered" in safety) == safe
    if safe:
        assert safety["input_violation"] == 0  # PPO's Gaussian samples are filtered to the input limits
    else:
        assert safety["input_violation"] > 0
