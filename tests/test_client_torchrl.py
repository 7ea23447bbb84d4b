"""TorchRL as a client: ``PettingZooWrapper(env)`` rollouts, specs, the global state, the infos, and a
tiny MAPPO (TorchRL's multi-agent PPO recipe) with and without ``ICBFSafetyWrapper``.

Needs the ``torchrl`` extra (``pip install -e ".[torchrl]"``; see docs/clients.md for the versions that
were run together).  Without torchrl the whole file is skipped.

TorchRL facts these tests pin down (see docs/clients.md):
- ``PettingZooWrapper`` tells a ParallelEnv from an AEC env by its type; it has no ``parallel=`` keyword
  (that one belongs to ``PettingZooEnv(task=...)``, which only builds PettingZoo's own bundled tasks).
- Its info spec is read from the infos of one ``reset()`` at construction: every key the env reports at
  reset is in the tensordict from the first reset on (as float32, per agent); a key that appeared only
  in ``step()`` would raise a KeyError.  The env and the wrapper report every key at reset.
"""

import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl", reason="TorchRL client tests need torchrl: pip install -e '.[torchrl]'")
pytest.importorskip("tensordict", reason="TorchRL client tests need tensordict (the torchrl extra)")

from tensordict.nn import TensorDictModule
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.envs.utils import check_env_specs

import maicbf_env
from maicbf_env.policies import make as make_policy
from maicbf_env.wrappers import ICBFSafetyWrapper

N = 4
ENV_INFO_KEYS = {
    "cost",
    "cost_input",
    "collision_agent",
    "collision_wall",
    "input_violation",
    "reached",
    "out_of_bounds",
    "min_distance",
}
FILTER_INFO_KEYS = {
    "filter_modified",
    "filter_triggered",
    "filter_backup",
    "filter_correction",
    "filter_min_barrier",
    "filter_n_constraints",
}

# TorchRL warns that it was tested with PettingZoo 1.24.3 only; the env needs a newer PettingZoo
pytestmark = [
    pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested"),
    pytest.mark.usefixtures("torch_one_thread"),
]


def torchrl_env(safe: bool, **kw):
    kw = {"n_agents": N, "world": "empty", "max_steps": 20, **kw}
    env = maicbf_env.parallel_env(**kw)
    if safe:
        env = ICBFSafetyWrapper(env)
    # the right call: no parallel= keyword (TorchRL detects a ParallelEnv by its type)
    return PettingZooWrapper(env, return_state=True, seed=0)


def test_parallel_keyword_is_refused_by_torchrl_itself():
    env = maicbf_env.parallel_env(n_agents=N, world="empty", max_steps=5)
    with pytest.raises(TypeError, match="parallel"):
        PettingZooWrapper(env, parallel=True)
    assert PettingZooWrapper(env).parallel  # detected from the type


@pytest.mark.parametrize("safe", [False, True], ids=["raw", "filtered"])
def test_specs_state_and_infos_from_reset_on(safe):
    tenv = torchrl_env(safe)
    check_env_specs(tenv)  # TorchRL's own consistency check: reset/step outputs match the specs
    assert list(tenv.group_map) == ["agent"] and tenv.group_map["agent"] == [f"agent_{i}" for i in range(N)]
    base = tenv._env.unwrapped
    assert tenv.observation_spec["agent", "observation"].shape == (N, base.swarm.obs_dim)
    assert tenv.full_action_spec["agent", "action"].shape == (N, base.swarm.n_input)
    assert tenv.observation_spec["state"].shape == base.state_space.shape

    td = tenv.reset()
    keys = set(td["agent", "info"].keys())
    want = ENV_INFO_KEYS | (FILTER_INFO_KEYS if safe else set())
    assert want <= keys, f"missing from the reset tensordict: {want - keys}"
    if not safe:
        assert not any(k.startswith("filter_") for k in keys)
    assert td["agent", "info", "cost"].shape == (N,)
    # the global state is env.state() of the wrapped env, and it agrees with the observations
    np.testing.assert_array_equal(td["state"].numpy(), tenv._env.state())
    layout = base.layout
    S = td["state"].reshape(N, -1)
    n, d = layout.n_state, layout.pos_dim
    own = layout.structured(td["agent", "observation"]).own
    torch.testing.assert_close(S[:, :d] - S[:, n : n + d], own[:, :d], atol=1e-5, rtol=0)


@pytest.mark.parametrize("safe", [False, True], ids=["raw", "filtered"])
def test_random_rollout_done_and_filter_effect(safe):
    tenv = torchrl_env(safe)
    torch.manual_seed(0)
    ro = tenv.rollout(30, break_when_any_done=False)  # random actions from the action spec (the +-3x Box)
    assert ro.batch_size == (30,)
    assert ro["next", "agent", "reward"].shape == (30, N, 1)
    assert ro["next", "state"].shape == (30,) + tenv.observation_spec["state"].shape
    # every agent is truncated together at max_steps=20, then TorchRL resets and goes on
    done = ro["next", "done"].squeeze(-1)
    assert done.nonzero().flatten().tolist() == [19]
    assert ro["next", "agent", "truncated"][19].all() and not ro["next", "agent", "terminated"].any()
    info = ro["next", "agent", "info"]
    assert info["cost"].shape == (30, N)
    assert torch.isfinite(ro["next", "agent", "reward"]).all()
    violations = info["input_violation"].sum().item()
    if safe:
        # the filter keeps the applied commands inside the input limits, and says what it changed
        assert violations == 0
        assert info["filter_modified"].sum() > 0
        assert info["cost_input"].sum() == 0
    else:
        assert violations > 0.5 * 30 * N  # random commands over the +-3x Box mostly exceed the limits


def test_seeded_wrapper_reproduces_the_first_reset():
    a, b = torchrl_env(False).reset(), torchrl_env(False).reset()
    torch.testing.assert_close(a["agent", "observation"], b["agent", "observation"])
    torch.testing.assert_close(a["state"], b["state"])


def numpy_policy_module(policy):
    """A TensorDictModule around a maicbf_env BatchPolicy (numpy in, numpy out): how a TorchRL user
    brings a non-torch controller to a rollout."""

    def act(obs):
        return torch.as_tensor(policy.act(obs.numpy()), dtype=torch.float32)

    return TensorDictModule(act, in_keys=[("agent", "observation")], out_keys=[("agent", "action")])


@pytest.mark.slow
def test_nominal_swap_collides_raw_and_is_safe_filtered():
    """8 agents swap across a 3 m circle with the goal-seeking LQR: unfiltered they collide in the
    middle (cost in the tensordict), filtered they do not."""
    kw = dict(n_agents=8, world="empty", max_steps=400, scenario="antipodal", area_size=3.0)
    cost = {}
    for safe in (False, True):
        env = maicbf_env.parallel_env(**kw)
        policy = make_policy("nominal", env)
        policy.reset(8, 0)
        tenv = PettingZooWrapper(ICBFSafetyWrapper(env) if safe else env, return_state=True, seed=0)
        ro = tenv.rollout(400, numpy_policy_module(policy), break_when_any_done=False)
        info = ro["next", "agent", "info"]
        cost[safe] = info["cost"].sum().item()
        if safe:
            assert info["filter_triggered"].sum() > 0
            assert info["min_distance"].min() > 2 * env.config.agent_radius
    assert cost[False] > 0, "the unfiltered swap should collide (else this test shows nothing)"
    assert cost[True] == 0


def _mappo_iterations(safe: bool, iters: int = 2):
    """TorchRL's multi-agent PPO recipe, tiny: shared-parameter actor on each agent's observation,
    centralised critic on the global state (MAPPO), the single-process collector, GAE, ClipPPOLoss."""
    from tensordict.nn import NormalParamExtractor
    from torch import nn

    try:  # TorchRL >= 0.12 calls the single-process collector Collector
        from torchrl.collectors import Collector
    except ImportError:
        from torchrl.collectors import SyncDataCollector as Collector
    from torchrl.envs import RewardSum, TransformedEnv
    from torchrl.modules import MLP, MultiAgentMLP, ProbabilisticActor, TanhNormal
    from torchrl.objectives import ClipPPOLoss, ValueEstimators

    torch.manual_seed(0)
    env = TransformedEnv(
        torchrl_env(safe, max_steps=25),
        RewardSum(in_keys=[("agent", "reward")], out_keys=[("agent", "episode_reward")]),
    )
    obs_dim = env.observation_spec["agent", "observation"].shape[-1]
    act_spec = env.full_action_spec["agent", "action"]
    m = act_spec.shape[-1]
    actor_net = nn.Sequential(
        MultiAgentMLP(
            n_agent_inputs=obs_dim,
            n_agent_outputs=2 * m,
            n_agents=N,
            centralized=False,
            share_params=True,
            depth=1,
            num_cells=32,
            activation_class=nn.Tanh,
        ),
        NormalParamExtractor(),
    )
    actor = ProbabilisticActor(
        TensorDictModule(
            actor_net, in_keys=[("agent", "observation")], out_keys=[("agent", "loc"), ("agent", "scale")]
        ),
        spec=act_spec,
        in_keys=[("agent", "loc"), ("agent", "scale")],
        out_keys=[("agent", "action")],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": act_spec.space.low, "high": act_spec.space.high},
        return_log_prob=True,
        log_prob_key=("agent", "sample_log_prob"),
    )
    state_dim = env.observation_spec["state"].shape[-1]
    critic = TensorDictModule(  # one value per agent from the global state
        nn.Sequential(MLP(in_features=state_dim, out_features=N, depth=1, num_cells=32), nn.Unflatten(-1, (N, 1))),
        in_keys=["state"],
        out_keys=[("agent", "state_value")],
    )
    frames = 50
    collector = Collector(env, actor, frames_per_batch=frames, total_frames=frames * iters, device="cpu")
    loss = ClipPPOLoss(
        actor_network=actor, critic_network=critic, clip_epsilon=0.2, entropy_coeff=1e-3, normalize_advantage=False
    )
    loss.set_keys(
        reward=("agent", "reward"),
        action=("agent", "action"),
        value=("agent", "state_value"),
        done=("agent", "done"),
        terminated=("agent", "terminated"),
        sample_log_prob=("agent", "sample_log_prob"),
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.99, lmbda=0.95)
    opt = torch.optim.Adam(loss.parameters(), 3e-4)
    before = [p.detach().clone() for p in loss.parameters()]
    batches = []
    for batch in collector:
        with torch.no_grad():
            loss.value_estimator(
                batch, params=loss.critic_network_params, target_params=loss.target_critic_network_params
            )
        out = loss(batch.reshape(-1))
        total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
        assert torch.isfinite(total), {k: v.item() for k, v in out.items()}
        opt.zero_grad()
        total.backward()
        opt.step()
        batches.append(batch)
    collector.shutdown()
    changed = any(not torch.equal(a, b) for a, b in zip(before, loss.parameters()))
    return batches, changed


@pytest.mark.slow
@pytest.mark.parametrize("safe", [False, True], ids=["raw", "filtered"])
def test_mappo_two_iterations(safe):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        batches, changed = _mappo_iterations(safe)
    assert len(batches) == 2 and changed, "MAPPO did not update its parameters"
    for b in batches:
        assert b.batch_size == (50,)
        info = b["next", "agent", "info"]
        assert info["cost"].shape == (50, N)
        assert ("filter_triggered" in info.keys()) == safe
        if safe:
            assert info["input_violation"].sum() == 0  # PPO's Box-wide samples are filtered to the limits
    # the episode return tracked by RewardSum reaches the batch (25-step episodes in 50-frame batches)
    assert batches[0]["next", "agent", "episode_reward"].abs().sum() > 0
