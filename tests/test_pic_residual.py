"""pic-residual (this project's PIC variant: MADDPG + GCN critic, k(x) underneath): training moves, checkpoints, scale, critic size."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import maicbf_env
from maicbf_env.baselines import pic_residual as pic
from maicbf_env.learning.checkpoint import CheckpointError, load_checkpoint
from maicbf_env.policies import BatchPolicy, load
from maicbf_env.runner import rollout


def tiny_config(tmp_path, **kw):
    base = dict(
        n_agents=4,
        world="maze",
        max_steps=40,
        total_steps=160,
        batch_size=32,
        update_every=20,
        action_repeat=2,
        actor_updates=2,
        critic_updates=2,
        hidden=32,
        eval_every=80,
        eval_seeds=(5,),
        out=str(tmp_path / "run"),
    )
    base.update(kw)
    return pic.PICConfig(**base)


def make_learner(cfg):
    env = maicbf_env.parallel_env(**cfg.env_kwargs())
    sw = env.unwrapped.swarm
    return pic.PICLearner(cfg, sw.layout, sw.config, sw.n_input, sw.action_bounds()[1], model=sw.model), env


def fill_replay(cfg, env, steps=36, seed=0):
    sw = env.unwrapped.swarm
    n = cfg.n_agents
    rep = pic.Replay(steps, n, sw.layout.dim, sw.layout.n_state + sw.layout.pos_dim, sw.n_input)
    rng = np.random.default_rng(seed)
    obs_d, _ = env.reset(seed=seed)
    obs, state = np.stack(list(obs_d.values())), env.state().reshape(n, -1)
    for _ in range(steps):
        a = rng.uniform(-1, 1, (n, sw.n_input))
        res = env.step_array(a * sw.action_bounds()[1])
        nxt = env.state().reshape(n, -1)
        rep.add(
            obs=obs,
            state=state,
            act=a,
            rew=res.reward,
            next_obs=res.obs,
            next_state=nxt,
            nom=np.zeros((n, sw.n_input)),
            next_nom=np.zeros((n, sw.n_input)),
        )
        obs, state = res.obs, nxt
    return rep


def test_critic_loss_moves_and_actor_gets_gradients(tmp_path):
    torch.manual_seed(0)
    cfg = tiny_config(tmp_path, critic_lr=1e-3, actor_lr=1e-3)
    learner, env = make_learner(cfg)
    rep = fill_replay(cfg, env)
    batch = rep.sample(36, np.random.default_rng(1))
    first = learner.update_critic(batch)
    for _ in range(30):
        last = learner.update_critic(batch)
    assert np.isfinite(first) and last < 0.5 * first  # fits a fixed batch: the TD loss falls
    before = [p.detach().clone() for p in learner.actor.parameters()]
    learner.update_actor(batch)
    assert any(not torch.equal(b, p) for b, p in zip(before, learner.actor.parameters()))


def test_train_few_iterations_logs_and_checkpoint(tmp_path):
    cfg = tiny_config(tmp_path)
    path = pic.train(cfg, progress=False)
    assert path.is_file() and path.with_suffix(".json").is_file()
    log = (tmp_path / "run" / "log.csv").read_text().splitlines()
    header = log[0].split(",")
    assert len(log) == 3 and "q_loss" in header and "eval_reach_rate" in header
    assert (tmp_path / "run" / "curve.png").stat().st_size > 1000
    ck = load_checkpoint(path, method="pic-residual")
    assert set(ck["state"]) == {"actor"}  # the critic is training-only: not in the policy checkpoint
    assert ck["extra"]["env_steps"] == 160
    policy = pic.load_policy(path=path)
    assert isinstance(policy, BatchPolicy) and policy.name == "pic-residual"


def test_resume_continues_from_last(tmp_path):
    cfg = tiny_config(tmp_path, total_steps=80, eval_every=80)
    pic.train(cfg, progress=False)
    last = load_checkpoint(tmp_path / "run" / "last.pt", method="pic-residual")
    assert last["extra"]["step"] == 80 and {"critic", "critic_target", "actor_opt"} <= set(last["state"])
    cfg2 = tiny_config(tmp_path, total_steps=160, eval_every=80)
    path = pic.train(cfg2, resume=True, progress=False)
    assert load_checkpoint(path, method="pic-residual")["extra"]["env_steps"] == 160
    rows = (tmp_path / "run" / "log.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["80", "160"]
    with pytest.raises(CheckpointError, match="n_agents"):
        pic.train(tiny_config(tmp_path, n_agents=5, total_steps=240), resume=True, progress=False)


def test_checkpoint_round_trip_and_corrupt_file(tmp_path):
    cfg = tiny_config(tmp_path)
    learner, env = make_learner(cfg)
    policy = learner.policy()
    path = policy.save(tmp_path / "p.pt")
    loaded = pic.load_policy(env, path=path)
    obs = np.random.default_rng(0).normal(size=(7, env.unwrapped.layout.dim)).astype(np.float32)
    np.testing.assert_allclose(loaded.act(obs), policy.act(obs), rtol=1e-6, atol=1e-7)
    payload = torch.load(path, weights_only=True)  # plain tensors and values: nothing to unpickle
    assert payload["method"] == "pic-residual" and set(payload["state"]) == {"actor"}
    np.testing.assert_allclose(pic.load(path, env).act(obs), loaded.act(obs))  # the load(path)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(path.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="bad.pt"):
        pic.load_policy(path=bad)
    with pytest.raises(FileNotFoundError):
        pic.load_policy(path=tmp_path / "missing.pt")
    # an env whose action Box differs from the trained one is refused
    other = maicbf_env.parallel_env(n_agents=4, world="maze", action_scale=2.0)
    with pytest.raises(CheckpointError, match="action bounds"):
        pic.load_policy(other, path=path)
    with pytest.raises(ValueError, match="observations"):
        loaded.act(obs[:, :10])


def test_critic_input_size_is_the_trained_n_and_permutation_invariant(tmp_path):
    cfg = tiny_config(tmp_path, n_agents=6)
    learner, env = make_learner(cfg)
    lay = env.unwrapped.layout
    assert learner.critic.adj.shape == (6, 6)
    # obs features + state part + action (+ the action in the waypoint frame, velocity actions)
    assert learner.node_dim == lay.dim + lay.n_state + lay.pos_dim + env.unwrapped.swarm.n_input + 3
    nodes = torch.randn(3, 6, learner.node_dim)
    perm = torch.randperm(6)
    q = learner.critic(nodes)  # per-agent readout: Q_i for each agent, permuted with the agents
    assert q.shape == (3, 6, 1)
    torch.testing.assert_close(learner.critic(nodes[:, perm]), q[:, perm])
    team = pic.PICCritic(6, learner.node_dim, 32, pool="max", readout="team")  # PIC's team Q: invariant
    torch.testing.assert_close(team(nodes[:, perm]), team(nodes))
    assert team(nodes).shape == (3, 1)
    with pytest.raises(ValueError, match="built for 6 agents"):
        learner.critic(torch.randn(3, 7, learner.node_dim))


@pytest.mark.parametrize("world", ["maze", "empty"])
def test_shipped_checkpoint_acts_at_4_and_256(world):
    policy = load("pic-residual", world=world)
    assert policy.name == "pic-residual"
    high = None
    for n in (4, 256):
        env = maicbf_env.parallel_env(n_agents=n, world=world, max_steps=3)
        policy = load("pic-residual", env, world=world)  # the layout check passes at any N
        acts = []
        res = rollout(env, policy, seed=0, on_step=lambda t, r: acts.append(r.obs.shape))
        assert res.steps == 3 and res.n_agents == n and acts[0] == (n, env.unwrapped.layout.dim)
        obs, _ = env.reset(seed=1)
        u = policy.act(np.stack(list(obs.values())))
        high = env.unwrapped.swarm.action_bounds()[1]
        assert u.shape == (n, 3) and np.all(np.abs(u) <= high + 1e-6)
    meta = json.loads(pic.CHECKPOINT_DIR.joinpath(f"pic-residual_{world}.json").read_text())
    assert (
        meta["config"]["train"]["n_agents"] == 8
        and "critic" not in load_checkpoint(pic.CHECKPOINT_DIR / f"pic-residual_{world}.pt")["state"]
    )


@pytest.mark.parametrize("dynamics", ["quadrotor", "double_integrator"])
def test_velocity_residual_with_zero_residual_is_k_of_x(tmp_path, dynamics):
    # "velocity_residual": the velocity reference is k(x)'s own plus the actor's residual, so a
    # zero residual must reproduce the env's saturated LQR k(x) exactly, agent by agent
    cfg = tiny_config(tmp_path, action="velocity_residual", dynamics=dynamics, residual_scale=0.5)
    learner, env = make_learner(cfg)
    with torch.no_grad():  # a zero actor output
        learner.actor.net[-1].weight.zero_()
        learner.actor.net[-1].bias.zero_()
    policy = learner.policy()
    sw, lay = env.unwrapped.swarm, env.unwrapped.layout
    obs_d, _ = env.reset(seed=2)
    obs = np.stack(list(obs_d.values()))
    for _ in range(25):
        policy.reset(cfg.n_agents)  # decide at every call
        x = lay.own_state(obs).astype(float)
        k = sw.model.nominal(-lay.waypoint_rel(obs).astype(float), x)
        np.testing.assert_allclose(policy.act(obs), k, rtol=1e-6, atol=1e-9)
        obs = env.step_array(k).obs
    # the critic judges the sum, in [-1, 1]: a residual moves it, clipped to the range
    zeros = torch.zeros(2, cfg.n_agents, sw.n_input)
    assert torch.all(learner.critic_action(torch.ones_like(zeros), zeros) == 0.5)
    assert torch.all(learner.critic_action(torch.ones_like(zeros), zeros + 0.8) == 1.0)


@pytest.mark.parametrize("actor_update,q_weight", [("own", 0.0), ("joint", 2.5)])
def test_actor_update_variants_move_the_actor(tmp_path, actor_update, q_weight):
    torch.manual_seed(0)
    cfg = tiny_config(tmp_path, actor_lr=1e-3, actor_update=actor_update, q_weight=q_weight, action_reg=1.0)
    learner, env = make_learner(cfg)
    batch = fill_replay(cfg, env).sample(36, np.random.default_rng(1))
    for _ in range(5):
        learner.update_critic(batch)
    before = [p.detach().clone() for p in learner.actor.parameters()]
    loss, q = learner.update_actor(batch)
    assert np.isfinite(loss) and np.isfinite(q)
    assert any(not torch.equal(b, p) for b, p in zip(before, learner.actor.parameters()))
    with pytest.raises(ValueError, match="actor_update"):
        tiny_config(tmp_path, actor_update="all")


def test_evaluation_never_builds_or_calls_the_critic(tmp_path, monkeypatch):
    """The centralized critic is training-only: a trained checkpoint acts at another N without it."""
    cfg = tiny_config(tmp_path, total_steps=80, eval_every=40, snapshots=True, eval_seeds=(5, 6, 7))
    path = pic.train(cfg, progress=False)
    # every evaluation's actor is kept as a loadable policy (to select on held-out seeds afterwards)
    snaps = sorted((tmp_path / "run" / "snapshots").glob("pic-residual_maze_*.pt"))
    assert [p.name for p in snaps] == ["pic-residual_maze_0000040.pt", "pic-residual_maze_0000080.pt"]
    assert load_checkpoint(snaps[-1], method="pic-residual")["extra"]["actor_from_step"] == 80

    def no_critic(*args, **kwargs):
        raise AssertionError("critic used at evaluation")

    monkeypatch.setattr(pic.PICCritic, "__init__", no_critic)
    monkeypatch.setattr(pic.PICCritic, "forward", no_critic)
    for p in (path, snaps[0]):
        res = rollout({"n_agents": 9, "world": "maze", "max_steps": 4}, pic.load(p), seed=0)
        assert res.steps == 4 and res.n_agents == 9  # trained with 4 agents, acts with 9


def test_actor_is_local_each_agent_acts_on_its_own_observation(tmp_path):
    """Decentralized execution: agent i's command depends on its own observation row only."""
    cfg = tiny_config(tmp_path, action="velocity_residual", residual_scale=0.5)
    learner, env = make_learner(cfg)
    policy = learner.policy()
    obs_d, _ = env.reset(seed=4)
    obs = np.stack(list(obs_d.values()))
    policy.reset(len(obs))
    u = policy.act(obs)
    changed = obs.copy()
    changed[2] += 0.3  # another agent's observation
    policy.reset(len(obs))
    u2 = policy.act(changed)
    np.testing.assert_array_equal(np.delete(u2, 2, axis=0), np.delete(u, 2, axis=0))
    assert not np.allclose(u2[2], u[2])


def test_pic_collects_scenes_side_by_side(tmp_path):
    """n_envs > 1: the scenes of one vector_env batch; every scene's decisions reach the replay."""
    from maicbf_env.baselines import pic_residual as pic

    cfg = pic.PICConfig(
        n_agents=3,
        world="maze",
        max_steps=20,
        total_steps=120,
        batch_size=8,
        update_every=20,
        actor_updates=1,
        critic_updates=1,
        eval_seeds=(1000,),
        out=str(tmp_path),
        n_envs=3,
    )
    path = pic.train(cfg, progress=False)
    assert path.is_file()
    import csv

    rows = list(csv.DictReader(open(tmp_path / "log.csv")))
    assert int(rows[-1]["step"]) == 120 and int(rows[-1]["episode"]) == 6  # 2 batches of 3 scenes x 20 steps


def test_pic_resumes_on_the_shared_loop(tmp_path):
    """The shared TrainingRun loop: a run stopped at 80 steps and resumed to 160 writes the rows and
    checkpoints of one run (last.pt with its replay buffer, the log continued)."""
    import csv

    from maicbf_env.baselines import pic_residual as pic

    kw = dict(
        n_agents=3,
        world="maze",
        max_steps=20,
        batch_size=8,
        update_every=20,
        actor_updates=1,
        critic_updates=1,
        eval_seeds=(1000,),
        eval_every=40,
        out=str(tmp_path),
    )
    pic.train(pic.PICConfig(total_steps=80, **kw), progress=False)
    assert (tmp_path / "last.pt").is_file() and (tmp_path / "replay.npz").is_file()
    pic.train(pic.PICConfig(total_steps=160, **kw), progress=False, resume=True)
    rows = list(csv.DictReader(open(tmp_path / "log.csv")))
    assert [int(r["step"]) for r in rows] == [40, 80, 120, 160]
