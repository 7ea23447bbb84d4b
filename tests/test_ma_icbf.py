"""MA-ICBF: torch k(x), f on the observation, the loss terms, networks, training, checkpoints, shipping."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import maicbf_env
from maicbf_env.dynamics import make_model
from maicbf_env.learning.buffer import RingBuffer
from maicbf_env.learning.checkpoint import CheckpointError
from maicbf_env.learning.losses import (
    ICBFLossConfig,
    box_inputs,
    derivative_hinge,
    derivative_terms,
    icbf_loss,
    input_bound_term,
    place_unsafe_states,
    safe_hinge,
    state_labels,
    unsafe_hinge,
    unsafe_inputs,
)
from maicbf_env.learning.ma_icbf import (
    CHECKPOINT_DIR,
    MAICBFConfig,
    MAICBFPolicy,
    _neighbour_inputs,
    load_policy,
    train,
)
from maicbf_env.learning.torch_dynamics import TorchNominal, model_matrices, obs_derivative
from maicbf_env.obs import ObsLayout
from maicbf_env.runner import rollout

torch.set_num_threads(1)
R = 0.1  # the env's default agent radius


def _env(n=16, world="maze", **kw):
    env = maicbf_env.parallel_env(n_agents=n, world=world, **kw)
    obs, _ = env.reset(seed=3)
    return env, np.stack([obs[a] for a in env.possible_agents])


def _policy(env, **cfg):
    sw = env.unwrapped.swarm
    cfg = MAICBFConfig(**{"point_hidden": (8, 16), "hidden": (16,), **cfg})
    return MAICBFPolicy(sw.layout, sw.model, cfg, sw.config.agent_radius)


# ----------------------------------------------------------------------------- k(x) and f in torch
@pytest.mark.parametrize("dyn", ["quadrotor", "double_integrator"])
def test_torch_nominal_equals_numpy(dyn):
    model = make_model(dyn)
    rng = np.random.default_rng(0)
    n, d = model.state_dim, model.pos_dim
    # errors from tiny (unsaturated) to large (saturated), states within and beyond the envelope
    err = rng.normal(0, 1, (400, d)) * np.geomspace(1e-4, 30, 400)[:, None]
    x = rng.normal(0, 1, (400, n)) * model.state_bound.clip(0.05)
    ref = model.nominal(err, x)
    got = TorchNominal(model)(torch.tensor(err), torch.tensor(x)).numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-7)


def test_torch_nominal_on_obs_equals_nominal_policy():
    env, obs = _env()
    sw = env.unwrapped.swarm
    ref = maicbf_env.policies.make("nominal", env).act(obs)
    got = TorchNominal(sw.model).from_obs(torch.from_numpy(obs), sw.layout).double().numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-7)


def test_obs_derivative_matches_one_env_step():
    # two agents near each other in the empty world: the neighbour slot keeps its identity for a step
    env = maicbf_env.parallel_env(n_agents=2, world="empty", max_steps=10)
    o, _ = env.reset(
        seed=0, options={"starts": [[5.0, 5.0, 1.0], [5.5, 5.2, 1.0]], "goals": [[1.0, 1.0, 1.0], [9.0, 9.0, 1.0]]}
    )
    base, sw = env.unwrapped, env.unwrapped.swarm
    sw.state[:, 3:5] = [[0.1, -0.05], [-0.12, 0.02]]  # moving, so the relative state changes
    sw.state[:, 6:8] = [[0.02, 0.0], [0.0, -0.03]]
    obs0 = sw.observe()[0]
    u = np.array([[0.1, -0.05, 0.1], [-0.08, 0.1, -0.1]])
    u_nb = _neighbour_inputs(sw, u)
    A_c, B_c = model_matrices(sw.model)
    rate = obs_derivative(
        torch.from_numpy(obs0), torch.tensor(u, dtype=torch.float32), torch.from_numpy(u_nb), sw.layout, A_c, B_c
    ).numpy()
    obs1 = base.step_array(u).obs
    fd = (obs1.astype(float) - obs0) / sw.config.dt
    lay = sw.layout
    np.testing.assert_allclose(rate[:, lay.own], fd[:, lay.own], atol=5e-3)
    np.testing.assert_allclose(rate[:, lay.neighbours], fd[:, lay.neighbours], atol=5e-3)
    np.testing.assert_allclose(rate[:, lay.waypoint], fd[:, lay.waypoint], atol=5e-3)


# ----------------------------------------------------------------------------- loss terms, known signs
def test_hinges_have_the_known_signs():
    h = torch.tensor([-0.5, 0.0, 0.5])
    assert safe_hinge(h).tolist() == [0.5, 0.0, 0.0]  # a safe pair with h < 0 is penalised
    assert unsafe_hinge(h).tolist() == [0.0, 0.0, 0.5]  # an unsafe pair with h > 0 is penalised
    assert safe_hinge(torch.tensor([0.01]), margin=0.02).item() == pytest.approx(0.01)
    # derivative hinge (-p^T v + q)_+: zero when p^T v >= q (h_dot + alpha h >= 0), positive otherwise
    assert derivative_hinge(torch.tensor([1.0, 0.2]), torch.tensor([0.5, 0.5])).tolist() == pytest.approx([0.0, 0.3])
    lim = torch.tensor([0.2, 0.2, 0.2])
    u = torch.tensor([[0.1, 0.0, -0.2], [0.3, 0.0, 0.0], [0.0, -0.4, 0.0]])
    assert input_bound_term(u, lim).tolist() == pytest.approx([0.0, 0.5, 1.0])  # one-sided, per agent


class _DistanceCert(torch.nn.Module):
    """h = (nearest neighbour distance - 2r) - 0.1 * sum(|u| / u_max): a hand-made ICBF."""

    def __init__(self, layout, u_limit):
        super().__init__()
        self.layout = layout
        self.u_limit = torch.as_tensor(u_limit, dtype=torch.float32)

    def forward(self, obs, u):
        s = self.layout.structured(obs)
        d = torch.linalg.vector_norm(s.neighbours[..., 0, :3], dim=-1)
        return d - 2 * R - 0.1 * (u.abs() / self.u_limit).sum(-1)


class _ZeroCtrl(torch.nn.Module):
    def __init__(self, u_limit):
        super().__init__()
        self.u_limit = torch.as_tensor(u_limit, dtype=torch.float32)
        self.w = torch.nn.Parameter(torch.zeros(()))

    def forward(self, obs):
        return torch.zeros(*obs.shape[:-1], len(self.u_limit)) * self.w


def _pair_obs(rel_v):
    """Two-agent obs: neighbour 0.5 m ahead in x, relative velocity ``rel_v`` (m/s) along x."""
    env = maicbf_env.parallel_env(n_agents=2, world="empty", max_steps=10)
    env.reset(
        seed=0, options={"starts": [[5.0, 5.0, 1.0], [5.5, 5.0, 1.0]], "goals": [[5.0, 5.0, 1.0], [5.5, 5.0, 1.0]]}
    )
    sw = env.unwrapped.swarm
    sw.state[1, 3] = rel_v
    return sw, sw.observe()[0][:1]


@pytest.mark.parametrize("rel_v,violated", [(-0.4, True), (0.1, False)])
def test_derivative_hinge_sign_on_a_hand_made_certificate(rel_v, violated):
    sw, obs = _pair_obs(rel_v)  # h = 0.3; closing at 0.4 m/s: h_dot + h < 0; opening: holds
    lay, model = sw.layout, sw.model
    A_c, B_c = model_matrices(model)
    t = derivative_terms(
        _ZeroCtrl(model.u_limit),
        _DistanceCert(lay, model.u_limit),
        TorchNominal(model),
        torch.from_numpy(obs),
        torch.zeros(1, lay.n_neighbors, 3),
        lay,
        A_c,
        B_c,
        alpha=1.0,
    )
    # at rest the nominal holds still (goal = start), so h_dot = relative speed along the line
    assert t["h_dot"].item() == pytest.approx(rel_v, abs=1e-4)
    hinge = derivative_hinge(t["p_v"], t["q"]).item()
    assert (hinge > 0) == violated
    if not violated:
        assert hinge == 0.0


def test_constant_positive_certificate_has_no_derivative_penalty():
    env, obs = _env(4, "empty")
    sw = env.unwrapped.swarm
    A_c, B_c = model_matrices(sw.model)

    class Const(torch.nn.Module):
        def forward(self, obs, u):
            return 0.3 + 0.0 * u.sum(-1) + 0.0 * obs.sum(-1)

    t = derivative_terms(
        _ZeroCtrl(sw.model.u_limit),
        Const(),
        TorchNominal(sw.model),
        torch.from_numpy(obs),
        None,
        sw.layout,
        A_c,
        B_c,
        alpha=1.0,
    )
    assert torch.all(t["p"] == 0) and torch.allclose(t["q"], torch.full((4,), -0.3))
    assert torch.all(derivative_hinge(t["p_v"], t["q"]) == 0)


def test_labels_and_samplers():
    env, obs = _env()
    lay = env.unwrapped.swarm.layout
    o = torch.from_numpy(obs)
    placed = place_unsafe_states(o, lay, R, torch.Generator().manual_seed(0))
    unsafe, dn, dw = state_labels(placed, lay, R)
    assert unsafe.all()  # every placed state is unsafe, by an agent within 2r or a wall within r
    assert ((dn < 2 * R) | (dw < R)).all()
    lim = torch.tensor(env.unwrapped.swarm.model.u_limit, dtype=torch.float32)
    uu = unsafe_inputs(torch.zeros(500, 3), lim, torch.Generator().manual_seed(1))
    assert ((uu.abs() > lim).sum(-1) == 1).all()  # exactly one component beyond its limit
    assert (box_inputs(500, lim).abs() <= lim).all()


def test_full_loss_penalises_a_certificate_that_calls_everything_safe():
    env, obs = _env()
    sw = env.unwrapped.swarm
    lay, model = sw.layout, sw.model
    A_c, B_c = model_matrices(model)

    class Always(torch.nn.Module):
        u_limit = torch.tensor(model.u_limit, dtype=torch.float32)

        def forward(self, obs, u):
            return torch.ones(obs.shape[:-1]) + 0.0 * u.sum(-1)

    ctrl = _ZeroCtrl(model.u_limit)
    cfg = ICBFLossConfig()
    _, st = icbf_loss(
        ctrl,
        Always(),
        TorchNominal(model),
        torch.from_numpy(obs),
        None,
        lay,
        A_c,
        B_c,
        R,
        cfg,
        torch.Generator().manual_seed(0),
    )
    assert st["loss_safe"] == 0.0 and st["loss_deriv"] == 0.0
    assert st["loss_unsafe"] == pytest.approx(1.0 + cfg.margin_unsafe)  # unsafe states and inputs all penalised
    assert st["loss_goal"] == 0.0 and st["acc_unsafe"] == 0.0


# ----------------------------------------------------------------------------- networks
def test_networks_invariant_to_neighbour_order_and_accept_0_to_K():
    env, obs = _env(32)
    pol = _policy(env)
    lay = pol.layout
    o = torch.from_numpy(obs)
    u = torch.zeros(len(obs), 3)
    perm = torch.randperm(lay.n_neighbors, generator=torch.Generator().manual_seed(0))
    nb = o[:, lay.neighbours].reshape(len(o), lay.n_neighbors, -1)
    o2 = o.clone()
    o2[:, lay.neighbours] = nb[:, perm].reshape(len(o), -1)
    with torch.no_grad():
        torch.testing.assert_close(pol.controller(o2), pol.controller(o))
        torch.testing.assert_close(pol.certificate(o2, u), pol.certificate(o, u))
        # 0..K present neighbours: finite outputs, and absent rows never matter (garbage padding)
        n = lay.n_state
        for k in range(lay.n_neighbors + 1):
            views = []
            for fill in (None, 1e3):
                ok = o.clone()
                blk = ok[:, lay.neighbours].reshape(len(o), lay.n_neighbors, lay.neighbour_width)
                blk[:, k:, n] = 0.0
                if fill is not None:
                    blk[:, k:, :n] = fill
                ok[:, lay.neighbours] = blk.reshape(len(o), -1)
                views.append(ok)
            a, b = pol.controller(views[0]), pol.controller(views[1])
            assert torch.isfinite(a).all()
            torch.testing.assert_close(a, b)
            torch.testing.assert_close(pol.certificate(views[0], u), pol.certificate(views[1], u))


def test_ring_buffer_keeps_the_newest():
    buf = RingBuffer(5, obs=(2,))
    buf.add(obs=np.arange(8, dtype=np.float32).reshape(4, 2))
    buf.add(obs=np.arange(8, 14, dtype=np.float32).reshape(3, 2))
    assert len(buf) == 5
    assert sorted(buf.data["obs"][:, 0].tolist()) == [4, 6, 8, 10, 12]
    with pytest.raises(ValueError, match="fields"):
        buf.add(other=np.zeros((1, 2)))
    assert buf.sample(7, np.random.default_rng(0))["obs"].shape == (7, 2)


# ----------------------------------------------------------------------------- training
def test_tiny_training_lowers_the_loss_and_resumes(tmp_path):
    from maicbf_env.learning.training import TrainLog

    cfg = MAICBFConfig(
        agents=4,
        world="empty",
        area_size=3.0,
        steps=240,
        episode_steps=120,
        eval_every=120,
        eval_steps=20,
        eval_seeds=1,
        batch=32,
        update_every=2,
        point_hidden=(8, 16),
        hidden=(16,),
    )
    train(cfg, tmp_path, progress=False)
    rows = TrainLog(tmp_path, resume=True).rows
    assert [r["step"] for r in rows] == [0, 120, 240]
    assert rows[2]["loss"] < rows[1]["loss"]  # mean loss over steps 120-240 vs 0-120
    assert (tmp_path / "curve.png").is_file() and (tmp_path / "final.pt").is_file()
    train(MAICBFConfig(**{**cfg.__dict__, "steps": 260, "eval_every": 20}), tmp_path, resume=True, progress=False)
    assert TrainLog(tmp_path, resume=True).rows[-1]["step"] == 260


@pytest.mark.slow
def test_short_training_lowers_loss_and_raises_reach(tmp_path):
    cfg = MAICBFConfig(
        agents=4,
        world="empty",
        area_size=3.0,
        steps=1200,
        episode_steps=300,
        eval_every=400,
        eval_steps=300,
        eval_seeds=2,
        batch=64,
        update_every=2,
        point_hidden=(8, 16),
        hidden=(32,),
        explore_noise=0.05,
    )
    train(cfg, tmp_path, progress=False)
    from maicbf_env.learning.training import TrainLog

    rows = TrainLog(tmp_path, resume=True).rows
    assert [r["step"] for r in rows] == [0, 400, 800, 1200]  # row 0: the untrained net
    assert rows[-1]["eval_reach_rate"] > rows[0]["eval_reach_rate"]
    assert rows[-1]["loss"] < rows[1]["loss"]  # mean loss over the last 400 steps vs the first 400
    assert (tmp_path / "curve.png").is_file() and (tmp_path / "final.pt").is_file()
    # resume continues from last.pt (weights, Adam state, step count)
    train(MAICBFConfig(**{**cfg.__dict__, "steps": 1300, "eval_every": 100}), tmp_path, resume=True, progress=False)
    assert TrainLog(tmp_path, resume=True).rows[-1]["step"] == 1300


# ----------------------------------------------------------------------------- checkpoints
def test_checkpoint_round_trip_and_clear_errors(tmp_path):
    env, obs = _env()
    pol = _policy(env)
    path = pol.save(tmp_path / "p.pt", extra={"step": 3})
    back = MAICBFPolicy.from_checkpoint(path, env)
    np.testing.assert_array_equal(back.act(obs), pol.act(obs))
    np.testing.assert_array_equal(back.h(obs, back.act(obs)), pol.h(obs, pol.act(obs)))
    assert (tmp_path / "p.json").is_file()
    # corrupt and truncated files name the file
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="corrupt.pt"):
        MAICBFPolicy.from_checkpoint(bad)
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    with pytest.raises(CheckpointError, match="trunc.pt"):
        MAICBFPolicy.from_checkpoint(trunc)
    # an env whose observation layout differs (4 neighbours instead of 8)
    other = maicbf_env.parallel_env(n_agents=16, world="maze", n_neighbors=4)
    with pytest.raises(CheckpointError, match="layout"):
        MAICBFPolicy.from_checkpoint(path, other)
    # mismatched network sizes: the config says one width, the weights hold another
    from maicbf_env.learning.checkpoint import load_checkpoint, save_checkpoint

    ck = load_checkpoint(path)
    ck["config"]["train"]["hidden"] = [24]
    save_checkpoint(tmp_path / "mismatch.pt", method="ma-icbf", config=ck["config"], state=ck["state"])
    with pytest.raises(CheckpointError, match="mismatch.pt.*controller"):
        MAICBFPolicy.from_checkpoint(tmp_path / "mismatch.pt")
    # another method's checkpoint
    save_checkpoint(tmp_path / "other.pt", method="macbf", config={}, state={})
    with pytest.raises(CheckpointError, match="macbf"):
        MAICBFPolicy.from_checkpoint(tmp_path / "other.pt")


def test_load_policy_errors():
    with pytest.raises(FileNotFoundError, match="m=3"):
        load_policy(m=3)
    with pytest.raises(ValueError, match="world"):
        load_policy(world="forest")
    with pytest.raises(TypeError, match="unexpected"):
        load_policy(m=16, hidden=3)


# ----------------------------------------------------------------------------- shipped checkpoints
SHIPPED = [m for m in (4, 8, 16) if (CHECKPOINT_DIR / f"ma-icbf_maze_m{m}.pt").is_file()]


@pytest.mark.skipif(not SHIPPED, reason="no shipped ma-icbf checkpoints yet")
def test_shipped_checkpoints_are_small_and_load_by_name():
    for m in SHIPPED:
        p = CHECKPOINT_DIR / f"ma-icbf_maze_m{m}.pt"
        assert p.stat().st_size < 1_000_000
        pol = maicbf_env.policies.load("ma-icbf", m=m)
        assert pol.name == "ma-icbf" and pol.extra["env_steps"] > 0


@pytest.mark.skipif(not SHIPPED, reason="no shipped ma-icbf checkpoints yet")
def test_shipped_checkpoint_acts_safely_at_256_through_the_wrapper():
    res = rollout({"n_agents": 256, "world": "maze"}, load_policy(m=max(SHIPPED)), safety="mpc-icbf", steps=50, seed=0)
    assert res.metrics["collision_avoidance_pct"] == 100.0
    assert res.metrics["input_violations"] == 0


@pytest.mark.slow
@pytest.mark.skipif(not SHIPPED, reason="no shipped ma-icbf checkpoints yet")
@pytest.mark.parametrize("m", [4, 8, 16])
def test_shipped_checkpoints_act_safely_at_1024_through_the_wrapper(m):
    if m not in SHIPPED:
        pytest.skip(f"m={m} not shipped")
    res = rollout({"n_agents": 1024, "world": "maze"}, load_policy(m=m), safety="mpc-icbf", steps=300, seed=1)
    assert res.metrics["collision_avoidance_pct"] == 100.0 and res.metrics["n_collided"] == 0
    assert res.metrics["input_violations"] == 0


# ----------------------------------------------------------------------------- paper momentum hook
def test_momentum_gradient_is_grad_of_c_wrt_own_position():
    env, obs = _env(16)
    pol = _policy(env)
    lay = pol.layout
    g = pol.momentum_gradient(obs)
    assert g.shape == (16, 3) and np.isfinite(g).all()
    # finite difference: move agent 0 by +eps in x, i.e. every slot that holds its position shifts
    eps = 1e-3
    o2 = obs.copy()
    o2[0, lay.pos_idx[0]] += eps  # own p - goal
    o2[0, lay.waypoint.start] -= eps  # waypoint - p
    nb = lay.neighbour_block(o2)
    nb[0, :, 0] -= eps * nb[0, :, lay.n_state]  # x_j - x_i where present
    wb = lay.wall_block(o2)
    wb[0, :, 0] -= eps * wb[0, :, 2]
    o2[:, lay.neighbours] = nb.reshape(16, -1)
    o2[:, lay.walls] = wb.reshape(16, -1)

    def c(o):
        with torch.no_grad():
            return float((pol.controller(torch.from_numpy(o))[0] ** 2).sum())

    assert (c(o2) - c(obs)) / eps == pytest.approx(g[0, 0], rel=0.05, abs=1e-4)


def test_paper_momentum_runs_through_rollout_and_needs_a_gradient():
    with pytest.raises(ValueError, match="momentum_gradient"):
        rollout({"n_agents": 8, "world": "maze", "max_steps": 5}, "nominal", safety={"momentum": "paper"})
    with pytest.raises(ValueError, match="momentum"):
        rollout({"n_agents": 8, "world": "maze", "max_steps": 5}, "nominal", safety={"momentum": "sideways"})
    if SHIPPED:
        res = rollout(
            {"n_agents": 32, "world": "maze", "max_steps": 40},
            load_policy(m=max(SHIPPED)),
            safety={"momentum": "paper"},
            seed=0,
        )
        assert res.metrics["collision_avoidance_pct"] == 100.0
