"""The faithful MAPPO and InforMARL: the actor alone maps the agent's own observation to
its command (no k(x) underneath), the last layer zeroed commands zero, the shipped checkpoints load
weights-only (the residual variants under their own names), the task reward is InforMARL's, and a
short training run on vector_env improves the deterministic return on a fixed seed."""

import importlib
from dataclasses import asdict

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import maicbf_env
from maicbf_env import policies
from maicbf_env.learning.checkpoint import CheckpointError
from maicbf_env.learning.ppo import PPOConfig, PPOPolicy, PPOTrainer, reference_action
from maicbf_env.learning.train_reward import TaskReward
from maicbf_env.runner import rollout

METHODS = ["mappo", "informarl"]
CKPT = maicbf_env.__path__[0] + "/checkpoints"


def module(method):
    return importlib.import_module(f"maicbf_env.baselines.{method}")


def config(method, **kw):
    mod = module(method)
    cls = mod.InforMARLConfig if method == "informarl" else mod.MAPPOConfig
    return cls(**kw)


def batch_obs(n=6, world="empty", seed=0, **opts):
    env = maicbf_env.parallel_env(n_agents=n, world=world, **opts)
    obs, _ = env.reset(seed=seed)
    return env, np.stack([obs[a] for a in env.possible_agents]).astype(np.float32)


def trained_looking_policy(method, env, seed=0):
    """A fresh faithful actor with its output layer scaled up (it starts at gain 0.01)."""
    torch.manual_seed(seed)
    mod = module(method)
    actor, _ = mod.build(asdict(config(method)), env.unwrapped.layout)
    with torch.no_grad():
        actor.mean.weight.mul_(100.0)
        actor.mean.bias.normal_()
    return PPOPolicy(actor, env.unwrapped.swarm.model, env.unwrapped.layout, method, residual=False)


def test_faithful_defaults_are_the_originals():
    c = PPOConfig()
    assert not c.residual and c.reward == "task" and c.init_log_std == 0.0
    assert (c.lr, c.clip, c.entropy_coef, c.gamma, c.gae_lambda, c.value_norm) == (5e-4, 0.2, 0.01, 0.99, 0.95, True)
    m = config("mappo")
    assert m.hidden == 64 and not m.residual
    i = config("informarl")
    assert (i.gnn_dim, i.gnn_heads, i.gnn_layers, i.gnn_average_heads) == (16, 3, 2, True)


@pytest.mark.parametrize("method", METHODS)
def test_command_depends_only_on_the_agents_own_observation(method):
    env, obs = batch_obs(n=6, world="maze", area_size=4.0)  # dense: neighbours and walls in range
    pol = trained_looking_policy(method, env)
    base = pol.act(obs)
    assert np.abs(base).max() > 0
    for i in range(len(obs)):
        np.testing.assert_allclose(pol.act(obs[i : i + 1])[0], base[i], rtol=1e-5, atol=1e-7)  # alone
        other = obs.copy()
        other[np.arange(len(obs)) != i] = obs[::-1][np.arange(len(obs)) != i] + 0.3  # everyone else changes
        np.testing.assert_allclose(pol.act(other)[i], base[i], rtol=1e-5, atol=1e-7)
    moved = obs.copy()
    moved[2, 0] += 0.5  # its own observation does matter
    assert not np.allclose(pol.act(moved)[2], base[2])


@pytest.mark.parametrize("method", METHODS)
def test_last_layer_zeroed_commands_zero_and_residual_commands_k(method):
    env, obs = batch_obs(n=5)
    pol = trained_looking_policy(method, env)
    with torch.no_grad():
        pol.actor.mean.weight.zero_()
        pol.actor.mean.bias.zero_()
    np.testing.assert_array_equal(pol.act(obs), 0.0)  # nothing hand-written underneath
    res = PPOPolicy(pol.actor, pol.model, pol.layout, method, residual=True)
    k = reference_action(pol.model, pol.layout, obs).astype(np.float64) * pol.u_limit
    np.testing.assert_allclose(res.act(obs), np.clip(k, -3 * pol.u_limit, 3 * pol.u_limit), rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("method", METHODS)
def test_shipped_checkpoints_weights_only_and_named_variants(method, tmp_path):
    import pathlib

    for path in sorted(pathlib.Path(CKPT).glob(f"{method}*.pt")):
        payload = torch.load(path, weights_only=True)
        assert payload["method"] == method and path.stat().st_size < 5_000_000
        faithful = not path.name.startswith(f"{method}-residual")
        assert bool(payload["config"]["residual"]) is (not faithful), path.name
        if faithful:
            assert payload["config"]["reward"] == "task"
    pol = policies.load(method, world="empty")
    assert isinstance(pol, PPOPolicy) and not pol.residual
    for world in ("empty", "maze"):
        res = policies.load(f"{method}-residual", world=world)
        assert isinstance(res, PPOPolicy) and res.residual
    maze = pathlib.Path(CKPT) / f"{method}_maze.pt"
    if maze.is_file():  # a faithful maze checkpoint: trained in the maze, the actor alone
        pm = policies.load(method, world="maze")
        assert isinstance(pm, PPOPolicy) and not pm.residual
        assert torch.load(maze, weights_only=True)["config"]["world"] == "maze"
    else:
        with pytest.raises(FileNotFoundError):
            policies.load(method, world="maze")
    env, obs = batch_obs(n=4)
    u = pol.act(obs)
    assert u.shape == (4, 3) and np.all(np.isfinite(u))
    r = rollout({"n_agents": 256, "world": "empty", "max_steps": 3}, pol, seed=0)  # any N
    assert r.steps == 3
    data = (pathlib.Path(CKPT) / f"{method}_empty.pt").read_bytes()
    bad = tmp_path / "corrupt.pt"
    for broken in (data[: len(data) // 2], data[:-120] + b"\x00" * 120, b"not a checkpoint" * 10):
        bad.write_bytes(broken)  # truncated, its zip directory overwritten, not a zip at all
        with pytest.raises(CheckpointError, match="corrupt.pt"):
            module(method).load_policy(path=bad)
    with pytest.raises(ValueError, match="variant"):
        module(method).load_policy(world="empty", variant="bogus")


def test_task_reward_is_informarls():
    import types

    env = maicbf_env.parallel_env(n_agents=3, world="empty")
    env.reset(
        seed=0, options={"starts": [[1, 1, 1], [1.3, 1, 1], [5, 5, 1]], "goals": [[8, 8, 1], [2, 8, 1], [5.05, 5, 1]]}
    )
    tr = TaskReward(env)
    base = env.unwrapped.swarm
    res = base.step(np.zeros((3, 3)))
    rem = base.remaining
    assert res.info["reached"].tolist() == [False, False, True]
    info = dict(res.info)
    info["collision_agent"] = np.array([True, True, False])  # as if 0 and 1 touched
    train, env_r = tr(types.SimpleNamespace(reward=res.reward, obs=res.obs, info=info))
    np.testing.assert_allclose(train, [-rem[0] - 5, -rem[1] - 5, 5.0], rtol=1e-5)
    np.testing.assert_allclose(env_r, res.reward)
    # no input-limit term: a violating command earns the same task reward
    res2 = base.step(np.tile(2 * base.model.u_limit, (3, 1)))
    assert res2.info["input_violation"].all()
    np.testing.assert_allclose(tr(res2)[0][:2], -base.remaining[:2], rtol=1e-5)
    with pytest.raises(ValueError, match="goal_reward"):
        TaskReward(env, goal_reward=-1)


def _det_returns(pol, seed, steps, n=4):
    """(task return, env return) per agent of the deterministic policy on one fixed seed."""
    env = maicbf_env.parallel_env(n_agents=n, world="empty")
    obs, _ = env.reset(seed=seed)
    task, sw = TaskReward(env), env.unwrapped.swarm
    ret = np.zeros(2)
    for _ in range(steps):
        res = sw.step(pol.act(np.stack([obs[a] for a in env.possible_agents])))
        obs = {a: res.obs[i] for i, a in enumerate(env.possible_agents)}
        ret += [float(np.mean(r)) for r in task(res)]
    return ret


def test_short_training_on_vector_env_improves_the_return(tmp_path):
    """~600k agent-steps (24 iterations of 64 scenes x 4 agents x 100 steps, ~35 s on one core): the
    deterministic actor, which starts at ~zero commands, flies toward the goals on seed 77
    (measured: task return per agent -422 -> -394 at 1 thread, -398 at 2)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # on a loaded 2-core machine 2 threads made it 5x slower
    mod = module("mappo")
    cfg = config(
        "mappo",
        n_agents=4,
        world="empty",
        n_envs=64,
        episode_steps=100,
        total_steps=64 * 100 * 24,
        eval_agents=4,
        eval_steps=10,
        eval_seeds=1,
        eval_every=10**7,
        seed=3,
    )
    trainer = PPOTrainer("mappo", cfg, mod.build, progress=False)
    before = _det_returns(trainer.policy(), seed=77, steps=100)
    trainer.run(tmp_path / "run")
    after = _det_returns(trainer.policy(), seed=77, steps=100)
    torch.set_num_threads(threads)
    assert after[0] > before[0] + 10.0, (before, after)  # the task return PPO maximizes
