"""GCBF baseline: the loss learns, checkpoints round-trip, one checkpoint acts at 4 and 1024 agents,
the refinement never increases the violation, and the sensing graph is O(N) (no N x N)."""

from __future__ import annotations


import numpy as np
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)  # the 2-core machine is shared: more threads only oversubscribe it

import maicbf_env
from maicbf_env.baselines import gcbf
from maicbf_env.learning.cbf_common import flatten_members, reference_action
from maicbf_env.learning.checkpoint import CheckpointError
from cbf_snapshots import snapshots


def _net(env, **kw):
    sw = env.unwrapped.swarm
    return gcbf._build(gcbf.GcbfConfig(**kw), sw.layout, sw.config.agent_radius, sw.model.dt)


def test_training_iterations_move_the_loss():
    torch.manual_seed(0)
    env, o, i = snapshots(steps=4)
    net = _net(env)
    ref = reference_action(net.model, net.layout, o).astype(np.float32)
    o_t, i_t, r_t = torch.from_numpy(o), torch.from_numpy(i), torch.from_numpy(ref)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    first, _ = gcbf.gcbf_loss(net, o_t, i_t, r_t)
    for _ in range(20):
        loss, _ = gcbf.gcbf_loss(net, o_t, i_t, r_t)
        opt.zero_grad()
        loss.backward()
        opt.step()
    last, stats = gcbf.gcbf_loss(net, o_t, i_t, r_t)
    assert float(last.detach()) < 0.7 * float(first.detach())
    assert set(stats) >= {"l_unsafe", "l_safe", "l_h_dot", "l_action", "acc_h_dot"}


def test_train_writes_resumable_checkpoint_log_and_curve(tmp_path):
    cfg = gcbf.GcbfConfig(
        n_agents=6,
        area_size=3.0,
        episode_steps=50,
        steps=60,
        update_every=30,
        inner_iter=2,
        batch_snapshots=8,
        log_every=30,
        eval_every=0,
        buffer_size=200,
    )
    path = gcbf.train(cfg, out=tmp_path, progress=False)
    assert path.is_file() and (tmp_path / "log.csv").is_file() and (tmp_path / "curve.png").is_file()
    assert path.stat().st_size < 1_000_000
    rows = (tmp_path / "log.csv").read_text().splitlines()
    assert len(rows) == 3 and "l_h_dot" in rows[0]
    gcbf.train(gcbf.GcbfConfig(**{**cfg.__dict__, "steps": 90}), out=tmp_path, resume=True, progress=False)
    rows = (tmp_path / "log.csv").read_text().splitlines()
    assert rows[-1].split(",")[0] == "90" and len(rows) == 4


def test_checkpoint_round_trip_and_bad_files(tmp_path):
    env, o, _ = snapshots(n_agents=6)
    net = _net(env)
    pol = gcbf.GcbfPolicy(net, refine=False)
    p = pol.save(tmp_path / "g.pt")
    again = gcbf.load_policy(env, path=p, refine=False)
    np.testing.assert_allclose(again.act(o[0]), pol.act(o[0]), rtol=1e-6, atol=1e-7)
    (tmp_path / "bad.pt").write_bytes(b"\x00" * 64)
    with pytest.raises(CheckpointError, match="bad.pt"):
        gcbf.load_policy(path=tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="layout"):
        gcbf.load_policy(maicbf_env.parallel_env(n_agents=4, n_wall_obs=2), path=p)


@pytest.mark.parametrize("n", [4, 1024])
def test_one_checkpoint_acts_at_4_and_1024(n):
    env = maicbf_env.parallel_env(n_agents=n, world="maze", max_steps=3)
    pol = maicbf_env.policies.load("gcbf", env, world="maze")
    obs, _ = env.unwrapped.swarm.reset(seed=1)
    u = pol.act(obs)
    assert u.shape == (n, 3) and np.isfinite(u).all()
    # GCBF keeps its commands within the input limits (its env clamps them)
    assert (np.abs(u) <= env.unwrapped.swarm.model.u_limit * (1 + 1e-6)).all()
    assert maicbf_env.runner.rollout(env, pol, steps=2, seed=1).steps == 2


def test_refinement_does_not_increase_violation():
    env = maicbf_env.parallel_env(n_agents=2, world="empty", max_steps=10)
    sw = env.unwrapped.swarm
    sw.reset(seed=0, options={"starts": [[4.86, 5.0], [5.14, 5.0]], "goals": [[8.0, 5.0], [2.0, 5.0]]})
    sw.state[0, 3], sw.state[1, 3] = 0.15, -0.15  # closing head on
    obs = sw.observe()[0]
    pol = gcbf.load_policy(env, world="maze")
    net = pol.net
    o = torch.from_numpy(obs)
    u_ref = torch.from_numpy(reference_action(net.model, net.layout, obs).astype(np.float32))
    with torch.no_grad():
        g = net.graph(o)
        h = net.barrier(g)
        v_net = net.h_dot_violation(o, g, h, net.action(u_ref, net.residual(g, u_ref)))
        v_nom = net.h_dot_violation(o, g, h, net.action(u_ref, torch.zeros(2, 3)))
        u = torch.from_numpy(pol.act(obs).astype(np.float32))
        v_ref = net.h_dot_violation(o, g, h, u)
    # the refined action is no worse than where refinement starts (nominal if it satisfies, else the net's)
    start = torch.where(v_nom <= 0, v_nom, v_net)
    assert (v_ref <= start + 1e-6).all()


def test_sensing_graph_is_linear_in_n_and_never_n_by_n():
    env = maicbf_env.parallel_env(n_agents=1024, world="maze", max_steps=3)
    sw = env.unwrapped.swarm
    obs, _ = sw.reset(seed=0)
    layout = sw.layout
    M = layout.n_neighbors + layout.n_wall_obs
    g = gcbf.sensing_graph(layout, torch.from_numpy(obs), 1.0)
    assert g.rel.shape == (1024, M, layout.n_state) and g.mask.shape == (1024, M)
    for t in (g.rel, g.mask, g.dist):
        assert t.numel() <= 1024 * M * layout.n_state  # O(N K) storage: no (N, N) object anywhere
    # every in-edge is a sensed member within the radius; there are at most K + Kw per agent
    assert bool((g.dist[g.mask] <= 1.0 + 1e-6).all())
    # O(N): 4x the agents give exactly 4x the graph and one barrier value per agent (the speed
    # itself is measured by benchmarks/bench_cbf_speed.py, not in a timed test)
    net = _net(env)
    big = gcbf.sensing_graph(layout, torch.from_numpy(np.tile(obs, (4, 1))), 1.0)
    for a, b in ((g.rel, big.rel), (g.mask, big.mask), (g.dist, big.dist)):
        assert b.numel() == 4 * a.numel()
    with torch.no_grad():
        h_small, h_big = net.barrier(g), net.barrier(big)
    assert h_big.shape[0] == 4 * h_small.shape[0] == 4 * 1024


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
def test_no_n_by_n_tensor_at_1024_in_acting_or_training(world):
    # every tensor the GCBF step creates at N = 1024 (graph, CBF, controller, refinement; and the
    # training loss with the neighbours' actions) is O(N (K + Kw) width): no (N, N) matrix, and
    # fewer elements than one (N x N = 1,048,576 > 1024 x 12 x 64). A dense pair computation
    # anywhere in the path fails this (checked on torch.cdist below).
    n = 1024
    env = maicbf_env.parallel_env(n_agents=n, world=world, max_steps=3)
    sw = env.unwrapped.swarm
    obs, _ = sw.reset(seed=0)
    sw.state[:, 3:5] += 0.15 * np.random.default_rng(0).standard_normal((n, 2))  # so refinement runs
    obs = sw.observe()[0]
    pol = gcbf.load_policy(env, world=world)
    net = pol.net
    M = net.layout.n_neighbors + net.layout.n_wall_obs
    width = max(max(p.shape) for p in net.parameters())  # the widest layer
    bound = n * M * width
    assert bound < n * n
    rec = _Shapes()
    with rec.mode:
        pol.act(obs)
    assert pol.last_info.get("refined_agents", 0) > 0  # the refinement loop was exercised
    assert rec.seen and rec.dense(n, bound) == []
    from maicbf_env.learning.cbf_common import neighbour_indices

    idx = torch.from_numpy(neighbour_indices(env.unwrapped))[None]
    ref = torch.from_numpy(reference_action(net.model, net.layout, obs).astype(np.float32))[None]
    train = _Shapes()
    with train.mode:
        loss, _ = gcbf.gcbf_loss(net, torch.from_numpy(obs)[None], idx, ref)
        loss.backward()
    assert train.seen and train.dense(n, bound) == []
    probe = _Shapes()  # the detector does see a dense pair computation
    with probe.mode:
        torch.cdist(torch.from_numpy(obs[:, :3]), torch.from_numpy(obs[:, :3]))
    assert probe.dense(n, bound)


def test_labels_from_distances():
    env = maicbf_env.parallel_env(n_agents=3, world="empty", max_steps=10)
    sw = env.unwrapped.swarm
    # agents 0, 1 at 0.3 m (inside 4r, outside 2r), at rest; agent 2 alone
    sw.reset(
        seed=0, options={"starts": [[3.0, 3.0], [3.3, 3.0], [7.0, 7.0]], "goals": [[1.0, 1.0], [2.0, 1.0], [8.0, 8.0]]}
    )
    net = _net(env)
    obs = torch.from_numpy(sw.observe()[0])
    unsafe, safe = net.labels(obs, net.graph(obs))
    assert unsafe.tolist() == [False, False, False] and safe.tolist() == [False, False, True]
    sw.state[0, 3] = 0.1  # agent 0 now flies at agent 1: inside the collision cone
    obs = torch.from_numpy(sw.observe()[0])
    unsafe, _ = net.labels(obs, net.graph(obs))
    assert unsafe.tolist() == [True, False, False]


def test_action_units_scale_the_residual_penalty():
    torch.manual_seed(0)
    env, o, i = snapshots(steps=3)
    net = _net(env)
    ref = torch.from_numpy(reference_action(net.model, net.layout, o).astype(np.float32))
    o_t, i_t = torch.from_numpy(o), torch.from_numpy(i)
    _, lim = gcbf.gcbf_loss(net, o_t, i_t, ref)
    net.cfg = gcbf.GcbfConfig(action_units="physical")
    _, phy = gcbf.gcbf_loss(net, o_t, i_t, ref)
    ratio = phy["l_action"] / lim["l_action"]
    u2 = net.model.u_limit**2
    assert lim["l_action"] > 0 and u2.min() * 0.99 <= ratio <= u2.max() * 1.01
    with pytest.raises(ValueError, match="action_units"):
        gcbf.GcbfConfig(action_units="newtons").validate()


@pytest.mark.parametrize("world", ["empty", "maze"])
def test_both_worlds_load_the_maze_checkpoint(world):
    # the maze checkpoint serves the empty world: it measured better there than the one trained in
    # open 4 m arenas (benchmarks/results/archive/baselines_record.md, "Which checkpoint serves the empty world")
    from maicbf_env.learning.cbf_common import shipped_checkpoint

    path = shipped_checkpoint("gcbf", world)
    assert path.name == "gcbf_maze.pt" and path.is_file() and path.stat().st_size < 1_000_000
    env = maicbf_env.parallel_env(n_agents=4, world=world, max_steps=3)
    pol = maicbf_env.policies.load("gcbf", env, world=world)
    assert pol.net.cfg.world == "maze"
    # the policy says which file serves the world and, for the empty world, why
    assert pol.checkpoint == path and "gcbf_maze.pt, trained in the maze world" in pol.checkpoint_note
    assert ("serves world='empty'" in pol.checkpoint_note and "held-out" in pol.checkpoint_note) == (world == "empty")
    obs, _ = env.unwrapped.swarm.reset(seed=0)
    assert np.isfinite(pol.act(obs)).all()


def test_init_from_starts_from_the_given_weights(tmp_path):
    # continued training (the empty-world fine-tune): with no update inside the budget, the result
    # carries the source checkpoint's weights exactly; a bad exploration start is rejected
    src = gcbf.load_policy(world="maze").net
    cfg = gcbf.GcbfConfig(
        n_agents=6,
        world="empty",
        area_size=3.0,
        episode_steps=50,
        steps=20,
        update_every=1000,
        inner_iter=1,
        batch_snapshots=4,
        log_every=20,
        eval_every=0,
        buffer_size=100,
        init_from=str(gcbf.shipped_checkpoint("gcbf", "maze")),
        explore_start=0.5,
    )
    got = gcbf.load_policy(path=gcbf.train(cfg, out=tmp_path, progress=False)).net
    a, b = gcbf._weights(src), gcbf._weights(got)
    assert all(torch.equal(a[p][k], b[p][k]) for p in a for k in a[p])
    assert got.cfg.world == "empty" and got.cfg.init_from == cfg.init_from
    with pytest.raises(ValueError, match="explore_start"):
        gcbf.GcbfConfig(explore_start=1.5).validate()


def test_flat_acting_path_equals_the_padded_one():
    # the fast path (flat present edges, segment softmax, FlatStep) gives the padded path's values
    from maicbf_env.learning.cbf_common import flatten_members

    env = maicbf_env.parallel_env(n_agents=64, world="maze", max_steps=3)
    sw = env.unwrapped.swarm
    sw.reset(seed=2)
    sw.state[:, 3:5] += 0.3 * np.random.default_rng(1).standard_normal((64, 2))
    obs = sw.observe()[0]
    pol = gcbf.load_policy(env, world="maze")
    net = pol.net
    o = torch.from_numpy(obs)
    u_ref = torch.from_numpy(reference_action(net.model, net.layout, obs).astype(np.float32))
    with torch.no_grad():
        g = net.graph(o)
        fm = flatten_members(g)
        h = net.barrier(g)
        torch.testing.assert_close(net.barrier_flat(fm.rel, fm), h, rtol=1e-5, atol=1e-6)
        res = net.residual(g, u_ref)
        torch.testing.assert_close(net.residual_flat(fm, u_ref), res, rtol=1e-5, atol=1e-6)
        r_try = res + 0.3 * torch.randn(res.shape, generator=torch.Generator().manual_seed(0))
        torch.testing.assert_close(
            pol.flat_violation(o, fm, h, u_ref)(r_try),
            net.h_dot_violation(o, g, h, net.action(u_ref, r_try)),
            rtol=1e-4,
            atol=1e-4,
        )


def test_train_on_vector_env_scenes(tmp_path):
    # n_envs = 2: two scenes per array step, each a snapshot in the buffer; the run completes
    p = gcbf.train(
        gcbf.GcbfConfig(
            n_agents=6,
            n_envs=2,
            area_size=3.0,
            episode_steps=20,
            steps=80,
            update_every=20,
            inner_iter=1,
            batch_snapshots=4,
            buffer_size=100,
            log_every=40,
            eval_every=0,
        ),
        out=tmp_path / "r",
        progress=False,
    )
    assert p.is_file() and gcbf.load_policy(path=p).net.cfg.n_envs == 2


def test_acting_copy_has_the_trained_nets_weights_and_leaves_it_intact():
    # the policy acts with plain weights computed once from the spectral-normalised ones: the same
    # barrier as the trained net, which keeps its parametrization (and saves as before)
    from torch.nn.utils import parametrize

    env = maicbf_env.parallel_env(n_agents=32, world="maze", max_steps=3)
    pol = maicbf_env.policies.load("gcbf", env, world="maze")
    obs, _ = env.unwrapped.swarm.reset(seed=4)
    o = torch.from_numpy(obs)
    with torch.no_grad():
        fm = flatten_members(pol.net.graph(o))
        h_trained = pol.net.barrier_flat(fm.rel, fm)
        h_acting = pol.acting_net.barrier_flat(fm.rel, fm)
    torch.testing.assert_close(h_acting, h_trained, rtol=0, atol=1e-6)
    assert not any(parametrize.is_parametrized(m) for m in pol.acting_net.modules())
    assert any(parametrize.is_parametrized(m) for m in pol.net.modules())
    assert not any(p.requires_grad for p in pol.acting_net.parameters())
