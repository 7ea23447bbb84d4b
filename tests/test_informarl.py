"""InforMARL's own pieces: the masked entity attention (absent entities are ignored, neighbour order
does not matter), the local actor, and the centralized critic's input (the whole env's observations,
pooled over its N agents).  Training, checkpoints, resume and CLI are checked for both PPO methods in
test_mappo.py (parametrized)."""

from dataclasses import asdict

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import maicbf_env
from maicbf_env.baselines import informarl
from maicbf_env.learning.ppo import PPOTrainer
from maicbf_env.runner import rollout


def make_obs(n_agents=24, world="maze", seed=0, options=None):
    # dense and short-sighted: some neighbour and wall slots present, some absent
    env = maicbf_env.parallel_env(n_agents=n_agents, world=world, area_size=6.0, sensing_radius=1.0)
    obs, _ = env.reset(seed=seed, options=options)
    return env.unwrapped.layout, torch.from_numpy(np.stack([obs[a] for a in env.possible_agents]))


def nets(layout):
    cfg = asdict(informarl.InforMARLConfig())
    actor, critic = informarl.build(cfg, layout)
    with torch.no_grad():  # a trained-looking output layer (it starts at gain 0.01)
        actor.mean.weight.mul_(100.0)
    return actor, critic


def test_attention_ignores_absent_entities_and_neighbour_order():
    layout, obs = make_obs()
    s = layout.structured(obs)
    assert s.neighbour_mask.any() and s.wall_mask.any() and not s.neighbour_mask.all()
    actor, _ = nets(layout)
    with torch.no_grad():
        base = actor(obs)
        # garbage in absent neighbour / wall slots changes nothing (the mask column says absent)
        junk = obs.clone()
        nb = layout.neighbour_block(junk)
        nb[..., : layout.n_state] = torch.where(
            s.neighbour_mask.unsqueeze(-1), nb[..., : layout.n_state], torch.full_like(nb[..., : layout.n_state], 7.0)
        )
        wb = layout.wall_block(junk)
        wb[..., :2] = torch.where(s.wall_mask.unsqueeze(-1), wb[..., :2], torch.full_like(wb[..., :2], -5.0))
        junk = torch.cat([junk[:, : layout.neighbours.start], nb.reshape(len(obs), -1), wb.reshape(len(obs), -1)], 1)
        torch.testing.assert_close(actor(junk), base)
        # permuting the neighbour slots (rows and masks together) changes nothing
        perm = torch.randperm(layout.n_neighbors, generator=torch.Generator().manual_seed(1))
        nb = layout.neighbour_block(obs)[:, perm]
        shuffled = torch.cat([obs[:, : layout.neighbours.start], nb.reshape(len(obs), -1), obs[:, layout.walls]], 1)
        torch.testing.assert_close(actor(shuffled), base, atol=1e-5, rtol=1e-5)
        # but a present neighbour does matter
        moved = obs.clone()
        i = int(torch.nonzero(s.neighbour_mask[:, 0])[0])
        moved[i, layout.neighbours.start] += 0.5
        assert not torch.allclose(actor(moved)[i], base[i])


def test_agent_with_nothing_sensed_still_acts():
    # alone in the middle of the empty arena: 3 m from the boundary walls (wall sensing 1.5 m)
    layout, obs = make_obs(n_agents=1, world="empty", options={"starts": [[3.0, 3.0, 1.0]], "goals": [[3.5, 3.0, 1.0]]})
    s = layout.structured(obs)
    assert not s.neighbour_mask.any() and not s.wall_mask.any()
    actor, _ = nets(layout)
    with torch.no_grad():
        a = actor(obs)
    assert torch.isfinite(a).all()


def test_critic_input_is_the_whole_env_and_pools_over_agents(tmp_path, monkeypatch):
    cfg = informarl.InforMARLConfig(
        n_agents=5,
        world="maze",
        n_envs=2,
        episode_steps=8,
        total_steps=16,
        eval_agents=5,
        eval_steps=5,
        eval_seeds=1,
        epochs=1,
        eval_every=10**6,
    )
    trainer = PPOTrainer("informarl", cfg, informarl.build, progress=False)
    obs = torch.from_numpy(trainer._reset_envs())
    cin = trainer.critic.critic_input(obs, torch.from_numpy(trainer._states()))
    assert cin.shape == (2, 5, trainer.layout.dim)  # every agent's local graph of the trained N = 5
    v = trainer.critic(cin)
    assert v.shape == (2, 5)
    # centralized: another agent's observation changes agent 0's value, but the actor's action of 0 stays
    other = cin.clone()
    other[0, 3] = other[0, 1]
    with torch.no_grad():
        assert not torch.allclose(trainer.critic(other)[0, 0], v[0, 0])
        torch.testing.assert_close(trainer.actor(other[0, :1]), trainer.actor(cin[0, :1]))
    with pytest.raises(ValueError, match="critic input"):
        trainer.critic.critic_input(obs[0], None)
    # evaluation never touches the critic
    path = trainer.run(tmp_path / "run")
    pol = informarl.load_policy(path=path)
    assert not any(isinstance(m, informarl.Critic) for m in pol.actor.modules())

    def no_critic(*args, **kwargs):
        raise AssertionError("critic used at evaluation")

    monkeypatch.setattr(informarl.Critic, "forward", no_critic)
    res = rollout({"n_agents": 40, "world": "maze", "max_steps": 3}, pol, seed=0)
    assert res.steps == 3


def test_bad_config():
    layout, _ = make_obs(n_agents=2)
    from maicbf_env.dynamics import make_model

    with pytest.raises(ValueError, match="multiple"):
        informarl.EntityAttention(layout, make_model("quadrotor"), dim=15, heads=2)
