"""MA-CBF baseline: the loss learns, checkpoints round-trip, one checkpoint acts at 4 and 1024 agents,
the refinement never increases the barrier violation."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)  # the 2-core machine is shared: more threads only oversubscribe it

import maicbf_env
from maicbf_env.baselines import macbf
from maicbf_env.learning.cbf_common import members_from_obs, reference_action, refine_actions, step_members
from maicbf_env.learning.checkpoint import CheckpointError
from cbf_snapshots import snapshots


def _net(env, **kw):
    sw = env.unwrapped.swarm
    return macbf._build(macbf.MacbfConfig(**kw), sw.layout, sw.config.agent_radius, sw.model.dt)


def test_training_iterations_move_the_loss():
    torch.manual_seed(0)
    env, o, i = snapshots(steps=4)
    net = _net(env)
    ref = reference_action(net.model, net.layout, o).astype(np.float32)
    o_t, i_t, r_t = torch.from_numpy(o), torch.from_numpy(i), torch.from_numpy(ref)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    first, _ = macbf.macbf_loss(net, o_t, i_t, r_t)
    for _ in range(20):
        loss, _ = macbf.macbf_loss(net, o_t, i_t, r_t)
        opt.zero_grad()
        loss.backward()
        opt.step()
    last, stats = macbf.macbf_loss(net, o_t, i_t, r_t)
    assert float(last.detach()) < 0.7 * float(first.detach())
    assert set(stats) >= {"l_dang", "l_safe", "l_deriv_dang", "l_action", "acc_deriv"}


def test_train_writes_resumable_checkpoint_log_and_curve(tmp_path):
    cfg = macbf.MacbfConfig(
        n_agents=6, area_size=3.0, episode_steps=50, steps=40, accum_steps=10, log_every=20, eval_every=0
    )
    path = macbf.train(cfg, out=tmp_path, progress=False)
    assert path.is_file() and (tmp_path / "log.csv").is_file() and (tmp_path / "curve.png").is_file()
    assert path.stat().st_size < 1_000_000
    rows = (tmp_path / "log.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith("step,update")
    # resume: continue from last.pt (weights, optimizer moments and counters) to 60 steps
    cfg2 = macbf.MacbfConfig(**{**cfg.__dict__, "steps": 60})
    macbf.train(cfg2, out=tmp_path, resume=True, progress=False)
    rows = (tmp_path / "log.csv").read_text().splitlines()
    assert rows[-1].split(",")[0] == "60" and len(rows) == 4


def test_checkpoint_round_trip_and_bad_files(tmp_path):
    env, o, _ = snapshots(n_agents=6)
    net = _net(env)
    pol = macbf.MacbfPolicy(net)
    p = pol.save(tmp_path / "m.pt")
    again = macbf.load_policy(env, path=p)
    np.testing.assert_allclose(again.act(o[0]), pol.act(o[0]), rtol=1e-6, atol=1e-7)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="bad.pt"):
        macbf.load_policy(path=bad)
    other = maicbf_env.parallel_env(n_agents=4, world="maze", n_neighbors=4)
    with pytest.raises(CheckpointError, match="layout"):
        macbf.load_policy(other, path=p)


@pytest.mark.parametrize("n", [4, 1024])
def test_one_checkpoint_acts_at_4_and_1024(n):
    env = maicbf_env.parallel_env(n_agents=n, world="maze", max_steps=3)
    pol = maicbf_env.policies.load("macbf", env, world="maze")
    obs, _ = env.unwrapped.swarm.reset(seed=1)
    u = pol.act(obs)
    assert u.shape == (n, 3) and np.isfinite(u).all()
    res = maicbf_env.runner.rollout(env, pol, steps=2, seed=1)
    assert res.steps == 2


def _head_on(gap=0.3, speed=0.15):
    """Two agents closing head on, `gap` apart, each at `speed`."""
    env = maicbf_env.parallel_env(n_agents=2, world="empty", max_steps=10)
    sw = env.unwrapped.swarm
    sw.reset(
        seed=0, options={"starts": [[5.0 - gap / 2, 5.0], [5.0 + gap / 2, 5.0]], "goals": [[8.0, 5.0], [2.0, 5.0]]}
    )
    sw.state[0, 3], sw.state[1, 3] = speed, -speed
    return env, sw.observe()[0]


def test_refinement_never_increases_violation_hand_made_barrier():
    # hand-made barrier h = d - 0.25 + 2 d' + d'' (distance, its rate and the relative tilt, which
    # the input moves within one step): refinement must never make its violation worse
    env, obs = _head_on()
    sw = env.unwrapped.swarm
    layout, model = sw.layout, sw.model
    o = torch.from_numpy(obs)
    A, B = torch.tensor(model.A, dtype=torch.float32), torch.tensor(model.B, dtype=torch.float32)
    m = members_from_obs(layout, o, radius=1.0)

    def h_of(mem):
        p = mem.rel[..., :3]
        v = mem.rel[..., 3:6]
        d = torch.linalg.vector_norm(p, dim=-1).clamp(min=1e-6)
        a = torch.nn.functional.pad(mem.rel[..., 6:8], (0, 1))  # horizontal accelerations (tilts)
        return (d - 0.25 + 2.0 * (p * v).sum(-1) / d + (p * a).sum(-1) / d) * mem.mask

    h0 = h_of(m)

    def violation(u):
        nxt = step_members(layout, A, B, o, m, u)
        return torch.relu(-(h_of(nxt) - h0 + model.dt * h0) * m.mask).sum(-1)

    u0 = torch.from_numpy(
        model.nominal(-layout.waypoint_rel(obs).astype(float), layout.own_state(obs).astype(float))
    ).float()
    v0 = violation(u0).detach()
    assert float(v0.sum()) > 0  # the case does violate
    gen = torch.Generator().manual_seed(0)
    # MA-CBF's plain steps, a wild step size, GCBF's Adam with its gradient noise (x 30)
    for lr, opt, noise in ((1.0, "sgd", 0.0), (50.0, "sgd", 0.0), (0.1, "adam", 0.0), (0.1, "adam", 30.0)):
        u, info = refine_actions(u0, violation, steps=40, lr=lr, optimizer=opt, noise=noise, generator=gen)
        v = violation(u).detach()  # re-evaluated here, not read from the refinement's own report
        assert (v <= v0 + 1e-9).all(), (lr, opt, noise)
        assert torch.allclose(v, info["violation_after"], atol=1e-9)
        if lr == 1.0:
            assert float(v.sum()) < 0.5 * float(v0.sum())  # and it does reduce the violation

    # a case where gradient steps diverge (step 10 on a quadratic: each step multiplies the error by
    # -19): the raw iterate ends far above the start, the refined action does not
    target = torch.tensor([[0.1, 0.0, 0.0], [0.0, -0.1, 0.0]])

    def bowl(u):
        return ((u - target) ** 2).sum(-1)

    start = torch.zeros(2, 3)
    u, info = refine_actions(start, bowl, steps=5, lr=10.0, optimizer="sgd")
    raw = start.clone()
    for _ in range(5):
        raw = raw - 10.0 * 2 * (raw - target)
    assert (bowl(raw) > 1e3 * bowl(start)).all()
    assert (bowl(u) <= bowl(start)).all() and info["iterations"] == 5


def test_policy_refinement_does_not_increase_its_violation():
    env, obs = _head_on(gap=0.28)
    pol = macbf.load_policy(env, world="maze")
    o = torch.from_numpy(obs)
    net = pol.net
    with torch.no_grad():
        m = net.members(o)
        h = net.barrier(m)
        u_ref = torch.from_numpy(reference_action(net.model, net.layout, obs).astype(np.float32))
        u_net = net.action(o, m, u_ref)
    fn = pol.violation(o, m, h)
    u = torch.from_numpy(pol.act(obs).astype(np.float32))
    with torch.no_grad():
        assert (fn(u) <= fn(u_net) + 1e-6).all()


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="safe_ratio"):
        macbf.MacbfConfig(danger_ratio=2.0, safe_ratio=1.5).validate()
    with pytest.raises(ValueError, match="world"):
        macbf.MacbfConfig(world="city").validate()
    with pytest.raises(ValueError, match="action_units"):
        macbf.MacbfConfig(action_units="newtons").validate()


def test_action_units_scale_the_action_hinge():
    # "physical" penalises u - k(x) in input units, "limits" over the input limits: same snapshots,
    # same weights, the physical hinge is smaller by about u_limit^2 (small deviations: quadratic)
    torch.manual_seed(0)
    env, o, i = snapshots(steps=3)
    net = _net(env)
    ref = torch.from_numpy(reference_action(net.model, net.layout, o).astype(np.float32))
    o_t, i_t = torch.from_numpy(o), torch.from_numpy(i)
    _, lim = macbf.macbf_loss(net, o_t, i_t, ref)
    net.cfg = macbf.MacbfConfig(action_units="physical")
    _, phy = macbf.macbf_loss(net, o_t, i_t, ref)
    assert lim["l_action"] > 0
    ratio = phy["l_action"] / lim["l_action"]
    u2 = net.model.u_limit**2
    assert u2.min() * 0.99 <= ratio <= u2.max() * 1.01


@pytest.mark.parametrize("world", ["empty", "maze"])
def test_each_world_loads_its_own_shipped_checkpoint(world):
    from maicbf_env.learning.cbf_common import shipped_checkpoint

    path = shipped_checkpoint("macbf", world)
    assert path.name == f"macbf_{world}.pt" and path.is_file() and path.stat().st_size < 1_000_000
    env = maicbf_env.parallel_env(n_agents=4, world=world, max_steps=3)
    pol = maicbf_env.policies.load("macbf", env, world=world)
    assert pol.net.cfg.world == world
    assert pol.checkpoint == path and pol.checkpoint_note == f"macbf: macbf_{world}.pt, trained in the {world} world"


class _Shapes:
    """Every tensor an op returns while active (torch's dispatch hook), to look for N x N objects."""

    def __init__(self):
        from torch.utils._python_dispatch import TorchDispatchMode

        seen = self.seen = []

        class Mode(TorchDispatchMode):
            def __torch_dispatch__(self, func, types, args=(), kwargs=None):
                out = func(*args, **(kwargs or {}))
                for t in out if isinstance(out, (tuple, list)) else (out,):
                    if isinstance(t, torch.Tensor):
                        seen.append((str(func), tuple(t.shape)))
                return out

        self.mode = Mode()

    def dense(self, n: int, bound: int) -> list:
        """Ops whose output has two axes >= n, or more than ``bound`` elements."""
        return [(f, s) for f, s in self.seen if sum(d >= n for d in s) >= 2 or int(np.prod(s, dtype=np.int64)) > bound]


@pytest.mark.parametrize("world", ["empty", "maze"])
def test_no_n_by_n_tensor_at_1024_in_acting_with_refinement(world, monkeypatch):
    # every tensor MA-CBF's acting path creates at N = 1024 (members, barrier, controller, the
    # refinement's gradient steps, its re-packed batches) is O(N (K + Kw) width): no tensor with two
    # axes >= N (no (N, N) object), none with more elements than 1024 x 12 x the widest layer; the
    # detector does see a dense pair computation
    from maicbf_env.learning import cbf_refine

    packs = []
    orig = cbf_refine._Batch.pack
    monkeypatch.setattr(cbf_refine._Batch, "pack", lambda self, keep: (packs.append(1), orig(self, keep)))
    n = 1024
    env = maicbf_env.parallel_env(n_agents=n, world=world, max_steps=3)
    sw = env.unwrapped.swarm
    sw.reset(seed=0)
    # a 0.3 m grid (every agent has medium-range members) with random velocities: refinement runs
    lo = sw.positions[:, :2].min(0)
    g = np.stack(np.meshgrid(np.arange(32), np.arange(32)), -1).reshape(-1, 2) * 0.3
    sw.state[:, :2] = lo + 0.5 + g
    sw.state[:, 3:5] = 0.3 * np.random.default_rng(0).standard_normal((n, 2))
    obs = sw.observe()[0]
    pol = macbf.load_policy(env, world=world)
    M = pol.layout.n_neighbors + pol.layout.n_wall_obs
    width = max(max(p.shape) for p in pol.net.parameters())
    bound = n * M * width
    rec = _Shapes()
    with rec.mode:
        pol.act(obs)
    assert pol.last_info.get("refined_agents", 0) > 0 and pol.last_info["iterations"] > 0 and packs
    assert rec.seen and rec.dense(n, bound) == []
    probe = _Shapes()
    with probe.mode:
        torch.cdist(torch.from_numpy(obs[:, :3]), torch.from_numpy(obs[:, :3]))
    assert probe.dense(n, bound)


def test_flat_acting_path_equals_the_padded_one():
    # the fast path (flat present members, FlatStep) gives the padded path's actions and violations
    env = maicbf_env.parallel_env(n_agents=64, world="maze", max_steps=3)
    sw = env.unwrapped.swarm
    sw.reset(seed=2)
    sw.state[:, 3:5] += 0.3 * np.random.default_rng(1).standard_normal((64, 2))
    obs = sw.observe()[0]
    pol = macbf.load_policy(env, world="maze")
    net = pol.net
    o = torch.from_numpy(obs)
    u_ref = torch.from_numpy(reference_action(net.model, net.layout, obs).astype(np.float32))
    with torch.no_grad():
        m = net.members(o)
        h = net.barrier(m)
        u_pad = net.action(o, m, u_ref)
        from maicbf_env.learning.cbf_common import flatten_members

        fm = flatten_members(m)
        torch.testing.assert_close(net.action_flat(o, fm, u_ref), u_pad, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(net.barrier_flat(fm.rel, fm.dist, fm.is_wall), fm.take(h), rtol=1e-5, atol=1e-6)
        u_try = u_pad + 0.05 * torch.randn(u_pad.shape, generator=torch.Generator().manual_seed(0))
        torch.testing.assert_close(
            pol.flat_violation(o, fm, fm.take(h))(u_try), pol.violation(o, m, h)(u_try), rtol=1e-4, atol=1e-5
        )


def test_explicit_gradient_matches_autograd():
    # the refinement's explicit backward pass equals autograd's gradient of the flat violation
    from maicbf_env.learning.cbf_common import flatten_members

    env = maicbf_env.parallel_env(n_agents=64, world="maze", max_steps=3)
    sw = env.unwrapped.swarm
    sw.reset(seed=2)
    sw.state[:, 3:5] += 0.3 * np.random.default_rng(1).standard_normal((64, 2))
    obs = sw.observe()[0]
    pol = macbf.load_policy(env, world="maze")
    net = pol.net
    o = torch.from_numpy(obs)
    with torch.no_grad():
        fm = flatten_members(net.members(o))
        h = net.barrier_flat(fm.rel, fm.dist, fm.is_wall)
    u = (0.1 * torch.randn(64, 3, generator=torch.Generator().manual_seed(0))).requires_grad_(True)
    v_auto = pol.flat_violation(o, fm, h)(u)
    (g_auto,) = torch.autograd.grad(v_auto.sum(), u)
    with torch.no_grad():
        v, g = pol.flat_violation_grad(o, fm, h)(u.detach())
    assert float(v_auto.sum()) > 0
    torch.testing.assert_close(v, v_auto.detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(g, g_auto, rtol=1e-4, atol=1e-5)


def test_vector_env_training_scene_indices_match_the_observation(tmp_path):
    # E scenes: each scene's neighbour indices (scene-local) point at the agents its observation
    # shows, so the joint derivative condition pairs every member with its own action; and a tiny
    # n_envs = 2 training run completes
    from maicbf_env.learning.cbf_common import scene_neighbour_indices
    from maicbf_env.vector_env import vector_env

    E, N = 3, 12
    venv = vector_env(E, n_agents=N, world="maze", area_size=3.0, max_steps=20, autoreset=False)
    sw = venv.unwrapped.swarm
    obs, _ = sw.reset(seed=[5, 6, 7])
    for _ in range(3):
        obs = sw.step(np.zeros((E * N, 3))).obs
    idx = scene_neighbour_indices(sw)
    assert idx.shape == (E, N, sw.layout.n_neighbors)
    s = sw.layout.structured(obs.reshape(E, N, -1))
    pos = sw.positions.reshape(E, N, -1)
    for e in range(E):
        for i in range(N):
            for k in range(idx.shape[-1]):
                j = idx[e, i, k]
                assert bool(s.neighbour_mask[e, i, k]) == (j >= 0)
                if j >= 0:
                    np.testing.assert_allclose(s.neighbours[e, i, k, :3], pos[e, j] - pos[e, i], atol=1e-5)
    p = macbf.train(
        macbf.MacbfConfig(
            n_agents=6, n_envs=2, area_size=3.0, episode_steps=20, steps=80, accum_steps=10, log_every=40, eval_every=0
        ),
        out=tmp_path / "r",
        progress=False,
    )
    assert p.is_file() and macbf.load_policy(path=p).net.cfg.n_envs == 2
