"""PIC as published: the actor's command depends only on the agent's own observation, its last layer
zeroed commands exactly zero, the critic is invariant to permuting the agents, checkpoints load
weights-only (corrupt files and the variant's files get a clear CheckpointError), training resumes,
and a short training run on vector_env improves the return on a fixed seed."""

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import maicbf_env
from maicbf_env import policies
from maicbf_env.baselines import pic
from maicbf_env.learning.checkpoint import CheckpointError, load_checkpoint
from maicbf_env.runner import rollout


def tiny(tmp_path, **kw):
    base = dict(
        n_agents=4,
        n_envs=4,
        episode_steps=40,
        total_steps=400,
        batch_size=64,
        hidden=32,
        eval_every=200,
        eval_agents=4,
        eval_steps=20,
        eval_seeds=1,
    )
    base.update(kw)
    return pic.PICConfig(**base)


def batch_obs(n=6, world="empty", seed=0, **opts):
    env = maicbf_env.parallel_env(n_agents=n, world=world, **opts)
    obs, _ = env.reset(seed=seed)
    return env, np.stack([obs[a] for a in env.possible_agents]).astype(np.float32)


def a_policy(tmp_path, seed=0):
    """A fresh run's actor with its output layer scaled up (it starts at 0.1x)."""
    torch.manual_seed(seed)
    run = pic.PICRun(tiny(tmp_path), tmp_path / "run", progress=False)
    with torch.no_grad():
        run.actor.mu.weight.mul_(30.0)
        run.actor.mu.bias.normal_()
    return run


def test_defaults_are_pics():
    c = pic.PICConfig()
    assert (c.tau, c.hidden, c.actor_lr, c.critic_lr, c.batch_size) == (0.01, 128, 1e-2, 1e-2, 1024)
    assert (c.update_every, c.actor_updates, c.critic_updates, c.noise_scale, c.grad_clip, c.action_reg) == (
        100,
        8,
        8,
        0.3,
        0.5,
        1e-3,
    )
    assert c.gamma == pytest.approx(0.95**0.5, abs=1e-3)  # PIC's 0.95 per 0.1 s, at dt = 0.05 s
    assert c.head == "softmax"  # PIC's own action form (its MPE actions), Gumbel exploration
    assert (c.task_dist_weight, c.task_goal_reward, c.task_collision_penalty) == (1.0, 5.0, 5.0)
    for bad in (dict(pool="sum"), dict(noise="pink"), dict(gamma=1.0), dict(batch_size=0), dict(actor_lr=-1.0)):
        with pytest.raises(ValueError):
            pic.PICConfig(**bad)


def test_command_depends_only_on_the_agents_own_observation(tmp_path):
    pol = a_policy(tmp_path).policy()
    env, obs = batch_obs(n=6, world="maze", area_size=4.0)  # dense: neighbours and walls in range
    base = pol.act(obs)
    assert np.abs(base).max() > 0 and np.all(np.abs(base) <= pol.act_high + 1e-9)
    for i in range(len(obs)):
        np.testing.assert_allclose(pol.act(obs[i : i + 1])[0], base[i], rtol=1e-5, atol=1e-7)  # alone
        other = obs.copy()
        others = np.arange(len(obs)) != i
        other[others] = obs[::-1][others] + 0.3  # everyone else changes
        np.testing.assert_allclose(pol.act(other)[i], base[i], rtol=1e-5, atol=1e-7)
    moved = obs.copy()
    moved[2, 0] += 0.5  # its own observation does matter
    assert not np.allclose(pol.act(moved)[2], base[2])


def test_last_layer_zeroed_commands_exactly_zero(tmp_path):
    pol = a_policy(tmp_path).policy()
    _, obs = batch_obs(n=5)
    with torch.no_grad():
        pol.actor.mu.weight.zero_()
        pol.actor.mu.bias.zero_()
    np.testing.assert_array_equal(pol.act(obs), 0.0)  # nothing hand-written underneath


def test_critic_is_permutation_invariant_and_takes_any_n(tmp_path):
    run = a_policy(tmp_path)
    torch.manual_seed(1)
    for n in (4, 7):
        obs = torch.randn(5, n, run.layout.dim)
        act = torch.rand(5, n, run.m) * 2 - 1
        q = run.critic(obs, act)
        assert q.shape == (5,)
        perm = torch.randperm(n)
        torch.testing.assert_close(run.critic(obs[:, perm], act[:, perm]), q, rtol=1e-5, atol=1e-5)
        act2 = act.clone()
        act2[:, 0] = -act2[:, 0]  # an agent's action matters
        assert not torch.allclose(run.critic(obs, act2), q)
    run.critic.pool = "max"
    torch.testing.assert_close(run.critic(obs[:, perm], act[:, perm]), run.critic(obs, act), rtol=1e-5, atol=1e-5)


def test_training_checkpoints_resume_and_corrupt_files(tmp_path):
    cfg = tiny(tmp_path)
    path = pic.train(cfg, tmp_path / "run", progress=False)
    out = tmp_path / "run"
    assert path == out / "final.pt" and (out / "log.csv").is_file() and (out / "curve.png").is_file()
    assert sorted(p.name for p in out.glob("snap_*.pt")) == ["snap_00000200.pt", "snap_00000400.pt"]
    payload = torch.load(path, weights_only=True)
    assert payload["method"] == "pic" and set(payload["state"]) == {"actor"}
    assert payload["extra"]["env_steps"] == 400 and payload["extra"]["agent_steps"] == 1600
    pol = pic.load_policy(path=path)
    assert isinstance(pol, policies.BatchPolicy) and pol.name == "pic"
    r = rollout({"n_agents": 64, "world": "empty", "max_steps": 3}, pol, seed=0)  # any N
    assert r.steps == 3
    env = maicbf_env.parallel_env(n_agents=4, world="empty")
    pic.load_policy(env, path=out / "last.pt")  # the resumable checkpoint holds the actor too
    with pytest.raises(CheckpointError, match="layout"):
        pic.load_policy(maicbf_env.parallel_env(n_agents=4, world="empty", n_neighbors=4), path=path)
    # resume continues from last.pt to the new total, with the replay buffer
    before = load_checkpoint(out / "last.pt", method="pic")["extra"]["updates"]
    pic.train(tiny(tmp_path, total_steps=600), out, resume=True, progress=False)
    last = load_checkpoint(out / "last.pt", method="pic")["extra"]
    assert last["step"] == 600 and last["updates"] > before
    with pytest.raises(CheckpointError, match="n_envs"):
        pic.train(tiny(tmp_path, total_steps=800, n_envs=2), out, resume=True, progress=False)
    data = path.read_bytes()
    bad = tmp_path / "corrupt.pt"
    for broken in (data[: len(data) // 2], data[:-120] + b"\x00" * 120, b"not a checkpoint" * 10):
        bad.write_bytes(broken)
        with pytest.raises(CheckpointError, match="corrupt.pt"):
            pic.load_policy(path=bad)
    with pytest.raises(CheckpointError, match="pic-residual"):  # the variant's files are another method
        pic.load_policy(path=pic.CHECKPOINT_DIR / "pic-residual_empty.pt")
    with pytest.raises(TypeError):
        pic.load_policy(world="empty", bogus=1)


def test_shipped_checkpoint_weights_only_and_the_variant_under_its_name():
    path = pic.CHECKPOINT_DIR / "pic_empty.pt"
    payload = torch.load(path, weights_only=True)
    assert payload["method"] == "pic" and set(payload["state"]) == {"actor"} and path.stat().st_size < 5_000_000
    assert payload["config"]["train"]["n_agents"] == 8 and payload["config"]["train"]["world"] == "empty"
    pol = policies.load("pic", world="empty")
    assert isinstance(pol, pic.PICPolicy)
    env, obs = batch_obs(n=4)
    u = policies.load("pic", env, world="empty").act(obs)
    assert u.shape == (4, 3) and np.all(np.isfinite(u))
    res = policies.load("pic-residual", world="maze")
    assert res.name == "pic-residual" and not isinstance(res, pic.PICPolicy)
    with pytest.raises(FileNotFoundError, match="maicbf train pic"):
        policies.load("pic", world="maze")


@pytest.mark.slow
def test_short_training_on_vector_env_improves_the_return(tmp_path):
    """The first 50,000 env steps of the shipped run's configuration (8 agents, 16 scenes per
    vector_env batch step, 400-step episodes, batch 256, PIC's learning rates held constant): the
    deterministic actor's env return on the fixed evaluation seeds 10000-10001 (1,500 steps) rises
    from the first evaluation (10,000 env steps) to the fifth (measured in the run's smoke phase:
    -3060 -> -1640).  2.5-5 minutes on one core (308 s beside other jobs)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    cfg = pic.PICConfig(
        n_agents=8,
        n_envs=16,
        episode_steps=400,
        total_steps=50_000,
        batch_size=256,
        eval_every=10_000,
        lr_decay=False,
        snapshot_every=0,
    )
    run = pic.PICRun(cfg, tmp_path / "run", progress=False)
    run.run()
    torch.set_num_threads(threads)
    rows = [r for r in run.log.rows if "eval_return" in r]
    assert [r["step"] for r in rows] == [10_000, 20_000, 30_000, 40_000, 50_000]
    assert rows[-1]["eval_return"] > rows[0]["eval_return"] + 500.0, [r["eval_return"] for r in rows]


def test_softmax_head_is_pics_mpe_action_form_and_round_trips(tmp_path):
    # --head softmax: 2m + 1 logits [stay, +e_1, -e_1, ...], the action p[+e_k] - p[-e_k] in [-1, 1];
    # zeroed output layer -> exactly 0; a short run with Gumbel exploration trains and its actor loads back
    cfg = tiny(tmp_path, head="softmax", total_steps=240, eval_every=120)
    path = pic.train(cfg, tmp_path / "soft", progress=False)
    pol = pic.load(path)
    assert pol.actor.head == "softmax" and pol.actor.mu.out_features == 2 * 3 + 1
    _, obs = batch_obs(n=5)
    u = pol.act(obs)
    assert u.shape == (5, 3) and (np.abs(u) <= pol.act_high + 1e-9).all()
    logits = torch.tensor([[0.0, 2.0, -1.0, 0.5, 0.5, -3.0, 1.0]])
    p = torch.softmax(logits, -1)[0]
    expected = torch.stack([p[1] - p[2], p[3] - p[4], p[5] - p[6]])
    torch.testing.assert_close(pol.actor.squash(logits)[0], expected)
    with torch.no_grad():
        pol.actor.mu.weight.zero_()
        pol.actor.mu.bias.zero_()
    np.testing.assert_array_equal(pol.act(obs), 0.0)
    with pytest.raises(ValueError, match="head"):
        pic.PICConfig(head="relu")


def test_archived_tanh_checkpoint_still_loads_and_acts():
    # the tanh form's checkpoint (pic_empty.pt before the softmax form replaced it) has no head in its
    # description beyond its arch: it loads as the tanh head and acts within the action Box
    path = Path(__file__).resolve().parent.parent / "benchmarks/results/archive/checkpoints/pic_empty_tanh_420k.pt"
    env, obs = batch_obs(n=6)
    pol = pic.load_policy(env, path=path)
    assert pol.actor.head == "tanh" and pol.actor.mu.out_features == 3
    u = pol.act(obs)
    assert u.shape == (6, 3) and (np.abs(u) <= pol.act_high + 1e-9).all()
