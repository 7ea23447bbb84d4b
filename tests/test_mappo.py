"""MAPPO and the shared PPO pieces (maicbf_env/learning/ppo.py); the generic checks run for InforMARL
too (parametrized), its own checks are in test_informarl.py.  Fast: tiny envs, a few iterations."""

import importlib
from dataclasses import asdict

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import maicbf_env
from maicbf_env.learning.checkpoint import CheckpointError
from maicbf_env.learning.ppo import PPOTrainer, RunningNorm, ValueNorm, compute_gae
from maicbf_env.policies import BatchPolicy
from maicbf_env.runner import rollout

METHODS = ["mappo", "informarl"]


def module(method):
    return importlib.import_module(f"maicbf_env.baselines.{method}")


def tiny_config(method, **kw):
    mod = module(method)
    cls = mod.InforMARLConfig if method == "informarl" else mod.MAPPOConfig
    base = dict(
        n_agents=4,
        world="empty",
        n_envs=2,
        episode_steps=16,
        total_steps=2 * 16 * 3,
        eval_agents=4,
        eval_steps=10,
        eval_seeds=1,
        epochs=2,
        minibatches=2,
        eval_every=10**6,
    )  # evaluate (and plot) once, at the end
    base.update(kw)
    return cls(**base)


# --------------------------------------------------------------------------- shared pieces
def test_gae_matches_hand_computation_and_bootstraps_truncation():
    r = torch.tensor([[1.0], [0.0], [2.0]])
    v = torch.tensor([[0.5], [0.2], [0.1]])
    nv = torch.tensor([[0.2], [0.1], [3.0]])  # the last one: value of the final (truncated) observation
    ends = torch.tensor([[0.0], [0.0], [1.0]])
    g, lam = 0.9, 0.8
    adv, ret = compute_gae(r, v, nv, ends, g, lam)
    d = [1.0 + g * 0.2 - 0.5, 0.0 + g * 0.1 - 0.2, 2.0 + g * 3.0 - 0.1]
    a2 = d[2]
    a1 = d[1] + g * lam * a2
    a0 = d[0] + g * lam * a1
    np.testing.assert_allclose(adv[:, 0].numpy(), [a0, a1, a2], rtol=1e-6)
    np.testing.assert_allclose(ret.numpy(), (adv + v).numpy())
    # an episode end stops the recursion
    adv2, _ = compute_gae(r, v, nv, torch.tensor([[0.0], [1.0], [1.0]]), g, lam)
    assert adv2[1, 0] == pytest.approx(d[1]) and adv2[0, 0] == pytest.approx(d[0] + g * lam * d[1])


def test_running_norm_and_value_norm():
    rn = RunningNorm(2)
    x = torch.randn(1000, 2) * torch.tensor([3.0, 0.1]) + torch.tensor([5.0, -1.0])
    rn.update(x[:400])
    rn.update(x[400:])
    np.testing.assert_allclose(rn.mean.numpy(), x.mean(0).numpy(), atol=1e-4)
    np.testing.assert_allclose(rn.var.numpy(), x.var(0, unbiased=False).numpy(), rtol=1e-3)
    z = rn(x)
    assert abs(float(z.mean())) < 0.05 and abs(float(z.std()) - 1.0) < 0.05
    mask = torch.zeros(1000, dtype=torch.bool)
    before = rn.mean.clone()
    rn.update(x, mask)  # nothing selected: no change
    assert torch.equal(before, rn.mean)
    vn = ValueNorm(beta=0.9)
    y = torch.randn(500) * 4 + 10
    for _ in range(200):
        vn.update(y)
    np.testing.assert_allclose(vn.denormalize(vn.normalize(y)).numpy(), y.numpy(), rtol=1e-5)
    assert abs(float(vn.normalize(y).mean())) < 0.05


# --------------------------------------------------------------------------- both methods
@pytest.mark.parametrize("method", METHODS)
def test_trains_a_few_iterations_and_moves(method, tmp_path):
    mod = module(method)
    cfg = tiny_config(method)
    trainer = PPOTrainer(method, cfg, mod.build, progress=False)
    before = [p.detach().clone() for p in trainer.actor.parameters()]
    path = trainer.run(tmp_path / "run")
    assert path.is_file() and path.with_suffix(".json").is_file()
    assert (tmp_path / "run" / "last.pt").is_file() and (tmp_path / "run" / "curve.png").is_file()
    rows = (tmp_path / "run" / "log.csv").read_text().splitlines()
    assert len(rows) == 1 + 3  # header + 3 iterations
    changed = [not torch.equal(a, b) for a, b in zip(before, trainer.actor.parameters())]
    assert all(changed), "every actor tensor must receive updates"
    import csv

    log = list(csv.DictReader((tmp_path / "run" / "log.csv").open()))
    vl = [float(r["value_loss"]) for r in log]
    ret = [float(r["episode_return"]) for r in log]
    assert all(np.isfinite(vl)) and len(set(vl)) == 3 and len(set(ret)) == 3  # they move
    assert log[-1]["eval_reach_rate"] != ""  # the last iteration evaluates through rollout
    assert trainer.step == cfg.total_steps


@pytest.mark.parametrize("method", METHODS)
def test_checkpoint_round_trip_weights_only(method, tmp_path):
    mod = module(method)
    trainer = PPOTrainer(method, tiny_config(method, total_steps=32), mod.build, progress=False)
    path = trainer.run(tmp_path / "run")
    payload = torch.load(path, weights_only=True)  # plain tensors and values: no objects to unpickle
    assert payload["method"] == method
    env = maicbf_env.parallel_env(n_agents=5, world="empty")
    pol = mod.load_policy(env, path=path)
    assert isinstance(pol, BatchPolicy) and pol.name == method
    obs, _ = env.reset(seed=3)
    batch = np.stack([obs[a] for a in env.possible_agents])
    np.testing.assert_allclose(pol.act(batch), trainer.policy().act(batch), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(mod.load(path, env).act(batch), pol.act(batch))  # the load(path)
    # corrupt / truncated / other-method files fail clearly, naming the file
    bad = tmp_path / "bad.pt"
    bad.write_bytes(path.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="bad.pt"):
        mod.load_policy(path=bad)
    other = "informarl" if method == "mappo" else "mappo"
    with pytest.raises(CheckpointError, match="expected"):
        module(other).load_policy(path=path)
    # an env with another observation layout is refused
    with pytest.raises(CheckpointError, match="layout"):
        mod.load_policy(maicbf_env.parallel_env(n_agents=5, world="empty", n_neighbors=4), path=path)
    with pytest.raises(FileNotFoundError):
        mod.load_policy(path=tmp_path / "missing.pt")


@pytest.mark.parametrize("method", METHODS)
def test_resume_continues_the_run(method, tmp_path):
    mod = module(method)
    out = tmp_path / "run"
    PPOTrainer(method, tiny_config(method, total_steps=32), mod.build, progress=False).run(out)
    t2 = PPOTrainer(method, tiny_config(method, total_steps=64), mod.build, progress=False)
    t2.run(out, resume=True)
    assert t2.step == 64 and t2.iteration == 2
    assert len((out / "log.csv").read_text().splitlines()) == 1 + 2
    with pytest.raises(CheckpointError, match="n_agents"):
        PPOTrainer(method, tiny_config(method, n_agents=3, total_steps=96), mod.build, progress=False).run(
            out, resume=True
        )


@pytest.mark.parametrize("method", METHODS)
def test_train_cli_writes_and_ships(method, tmp_path):
    mod = module(method)
    ship = tmp_path / "ship" / f"{method}_empty.pt"
    rc = mod.train_cli(
        [
            "--agents",
            "3",
            "--world",
            "empty",
            "--steps",
            "20",
            "--envs",
            "2",
            "--episode-steps",
            "10",
            "--eval-steps",
            "5",
            "--eval-seeds",
            "1",
            "--epochs",
            "1",
            "--out",
            str(tmp_path / "cli"),
            "--quiet",
            "--ship",
            str(ship),
        ]
    )
    assert rc == 0 and ship.is_file() and ship.with_suffix(".json").is_file()
    import json

    meta = json.loads(ship.with_suffix(".json").read_text())
    assert meta["extra"]["env_steps"] == 20 and meta["extra"]["command"].startswith(f"maicbf train {method}")
    with pytest.raises(SystemExit):
        mod.train_cli(["--agents", "0"])


def _shipped():
    """(registered name, world) of every shipped MAPPO / InforMARL checkpoint (faithful and residual)."""
    import pathlib

    out = []
    for p in sorted((pathlib.Path(maicbf_env.__path__[0]) / "checkpoints").glob("*.pt")):
        name, _, world = p.stem.rpartition("_")
        if name.split("-")[0] in METHODS:
            out.append((name, world))
    return out


@pytest.mark.parametrize("method, world", _shipped())
def test_shipped_checkpoint_acts_at_4_and_256_agents(method, world):
    pol = maicbf_env.policies.load(method, world=world)
    for n in (4, 256):
        seen = []
        res = rollout(
            {"n_agents": n, "world": world, "max_steps": 5}, pol, seed=0, on_step=lambda t, r: seen.append(r.obs.shape)
        )
        assert res.steps == 5 and res.n_agents == n and seen[0] == (n, 95)
    env = maicbf_env.parallel_env(n_agents=256, world=world)
    obs, _ = env.reset(seed=1)
    u = pol.act(np.stack([obs[a] for a in env.possible_agents]))
    lim = env.unwrapped.swarm.model.u_limit
    assert u.shape == (256, 3) and np.all(np.isfinite(u)) and np.all(np.abs(u) <= 3 * lim + 1e-9)


# --------------------------------------------------------------------------- MAPPO's centralized critic
def test_mappo_critic_input_size_and_never_needed_at_evaluation(tmp_path, monkeypatch):
    mod = module("mappo")
    cfg = tiny_config("mappo", n_agents=6, total_steps=32)
    trainer = PPOTrainer("mappo", cfg, mod.build, progress=False)
    obs = torch.from_numpy(trainer._reset_envs())
    states = torch.from_numpy(trainer._states())
    layout = trainer.layout
    assert states.shape == (cfg.n_envs, 6 * (layout.n_state + layout.pos_dim))  # env.state(): N (n + d)
    cin = trainer.critic.critic_input(obs, states)
    # agent-specific global state: the local observation + 2 (n + d) pooled relative states
    assert cin.shape == (cfg.n_envs, 6, layout.dim + 2 * (layout.n_state + layout.pos_dim))
    assert cin.shape[-1] == trainer.critic.input_dim == trainer.critic.norm.mean.shape[0]
    assert trainer.critic(cin).shape == (cfg.n_envs, 6)
    torch.testing.assert_close(cin[..., : layout.dim], obs)
    with pytest.raises(ValueError, match="global state"):
        trainer.critic.critic_input(obs, states[:, :-11])  # a state of 5 agents for 6 observations
    # the summary is each agent's view of all the others: brute force for agent 0 of env 0
    per = states[0].reshape(6, -1)
    rel = torch.cat([per[1:, :8] - per[0, :8], per[1:, 8:] - per[0, :3]], dim=1)
    torch.testing.assert_close(cin[0, 0, layout.dim :], torch.cat([rel.mean(0), rel.max(0).values]))
    # evaluation: the loaded policy holds only the actor and acts from local observations alone
    path = trainer.run(tmp_path / "run")
    pol = mod.load_policy(path=path)
    assert not any(isinstance(m, mod.Critic) for m in pol.actor.modules())

    def no_critic(*args, **kwargs):
        raise AssertionError("critic used at evaluation")

    monkeypatch.setattr(mod.Critic, "forward", no_critic)
    monkeypatch.setattr(mod.Critic, "critic_input", no_critic)
    res = rollout({"n_agents": 32, "world": "empty", "max_steps": 3}, pol, seed=0)
    assert res.steps == 3


def test_mappo_actor_is_local_and_size_free():
    """The actor maps each row on its own: an agent's action depends on its observation only."""
    mod = module("mappo")
    actor, _ = mod.build(asdict(tiny_config("mappo")), maicbf_env.parallel_env(n_agents=2).unwrapped.layout)
    x = torch.randn(10, 95)
    a_all = actor(x)
    torch.testing.assert_close(actor(x[3:4]), a_all[3:4])
    x2 = x.clone()
    x2[5] += 1.0
    torch.testing.assert_close(actor(x2)[:5], a_all[:5])


@pytest.mark.parametrize(
    "bad",
    [{"n_envs": 0}, {"episode_steps": -1}, {"gamma": 1.5}, {"clip": 0.0}, {"lr": float("nan")}, {"world": "forest"}],
)
def test_bad_training_config(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        PPOTrainer("mappo", tiny_config("mappo", **bad), module("mappo").build, progress=False)


def test_load_policy_bad_arguments():
    mod = module("mappo")
    with pytest.raises(ValueError, match="world"):
        mod.load_policy(world="forest")
    with pytest.raises(TypeError, match="unexpected"):
        mod.load_policy(world="empty", temperature=2)
