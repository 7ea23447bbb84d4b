"""MA-ICBF with the safety filter in the training loop: the filter term, the collection, the CLI checks."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from maicbf_env.learning.losses import ICBFLossConfig, filter_term, icbf_loss
from maicbf_env.learning.ma_icbf import MAICBFConfig, MAICBFPolicy, train, train_cli
from maicbf_env.learning.training import TrainLog

torch.set_num_threads(1)


def test_filter_term_pulls_only_where_the_filter_modified():
    lim = torch.tensor([0.5, 0.5, 1.0])
    u = torch.tensor([[0.5, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.0, 1.0]])
    uf = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    mod = torch.tensor([True, False, True])
    # relative to the limits: (0.5/0.5)^2 = 1 where modified, 0 where the filter let the proposal pass
    assert filter_term(u, uf, mod, lim).tolist() == pytest.approx([1.0, 0.0, 1.0])
    assert filter_term(uf, uf, mod, lim).tolist() == pytest.approx([0.0, 0.0, 0.0])


def _small_policy(n=8):
    import maicbf_env

    env = maicbf_env.parallel_env(n_agents=n, world="empty", area_size=3.0)
    obs, _ = env.reset(seed=1)
    sw = env.unwrapped.swarm
    cfg = MAICBFConfig(point_hidden=(8, 16), hidden=(16,))
    pol = MAICBFPolicy(sw.layout, sw.model, cfg, sw.config.agent_radius)
    return pol, torch.from_numpy(np.stack([obs[a] for a in env.possible_agents])), sw


def test_filter_term_in_the_loss_and_its_gradient_moves_the_proposal_towards_the_filtered_action():
    pol, obs, sw = _small_policy()
    u_nb = torch.zeros(obs.shape[0], sw.layout.n_neighbors, sw.n_input)
    with torch.no_grad():
        u0 = pol.control(obs)
    uf = torch.zeros_like(u0)
    mod = torch.ones(obs.shape[0], dtype=torch.bool)
    cfg = ICBFLossConfig(w_deriv=0, w_safe=0, w_unsafe=0, w_goal=0, w_input=0, w_filter=1.0)
    with pytest.raises(ValueError, match="u_filtered"):
        icbf_loss(pol.controller, pol.certificate, pol.nominal, obs, u_nb, sw.layout, pol.A_c, pol.B_c, 0.1, cfg)
    opt = torch.optim.SGD(pol.controller.parameters(), lr=0.05)
    first = None
    for _ in range(30):
        loss, st = icbf_loss(
            pol.controller,
            pol.certificate,
            pol.nominal,
            obs,
            u_nb,
            sw.layout,
            pol.A_c,
            pol.B_c,
            0.1,
            cfg,
            u_filtered=uf,
            modified=mod,
        )
        first = st["loss_filter"] if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert st["loss_filter"] < 0.5 * first  # the proposal came closer to the (here: zero) filtered action


def test_training_with_the_filter_in_the_loop_logs_filtered_evaluations(tmp_path):
    cfg = MAICBFConfig(
        agents=6,
        world="empty",
        area_size=3.0,
        steps=60,
        episode_steps=60,
        eval_every=60,
        eval_steps=15,
        eval_seeds=1,
        batch=32,
        update_every=4,
        point_hidden=(8, 16),
        hidden=(16,),
        collect_safety="mpc-icbf",
        zero_init=True,
        loss=ICBFLossConfig(w_filter=1.0),
    )
    pol = train(cfg, tmp_path, progress=False)
    rows = TrainLog(tmp_path, resume=True).rows
    assert [r["step"] for r in rows] == [0, 60]
    last = rows[-1]
    assert last["evalf_collision_avoidance_pct"] == 100.0  # evaluated under the filter it trains with
    assert "evalf_mpc_icbf_triggers" in last and 0.0 <= last["frac_filter_modified"] <= 1.0
    assert "loss_filter" in last
    back = MAICBFPolicy.from_checkpoint(tmp_path / "final.pt")
    assert back.cfg.collect_safety == "mpc-icbf" and back.cfg.loss.w_filter == 1.0
    assert isinstance(pol, MAICBFPolicy)


def _one_step_config(**kw) -> MAICBFConfig:
    """A 1-step run of 4 agents whose batch (512) exceeds its samples: no Adam update happens."""
    return MAICBFConfig(
        agents=4,
        world="empty",
        area_size=3.0,
        steps=1,
        episode_steps=10,
        eval_every=1,
        eval_steps=5,
        eval_seeds=1,
        batch=512,
        point_hidden=(8, 16),
        hidden=(16,),
        **kw,
    )


def test_zero_init_starts_at_the_nominal(tmp_path):
    cfg = _one_step_config(zero_init=True)
    pol = train(cfg, tmp_path, progress=False)  # batch > samples: no update, the controller stays at zero
    _, obs, _ = _small_policy(4)
    with torch.no_grad():
        assert torch.equal(pol.controller(obs), torch.zeros(4, 3))


def test_cli_rejects_a_filter_weight_without_the_filter_in_the_loop(tmp_path):
    with pytest.raises(SystemExit):
        train_cli(["--steps", "2", "--w-filter", "1", "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        train_cli(["--steps", "2", "--w-goal", "-1", "--out", str(tmp_path)])


def test_load_policy_world_picks_the_empty_checkpoint_where_one_ships():
    from maicbf_env.learning.ma_icbf import CHECKPOINT_DIR, load_policy

    empty = CHECKPOINT_DIR / "ma-icbf_empty_m16.pt"
    if not empty.is_file():
        pytest.skip("no empty-world checkpoint shipped")
    pe, pm = load_policy(m=16, world="empty"), load_policy(m=16)
    assert pe.cfg.world == "empty" and pm.cfg.world == "maze"
    assert load_policy(m=4, world="empty").cfg.world == "maze"  # no empty m=4: the maze one
    assert empty.stat().st_size < 1_000_000


def test_velocity_gain_is_the_exact_constant_input_response():
    from maicbf_env.dynamics import make_model
    from maicbf_env.learning.losses import velocity_gain

    model = make_model("quadrotor")
    G = velocity_gain(model.A_c, model.B_c, model.vel_idx, 1.0)
    # the horizontal input is a tilt rate (two integrations to the velocity: T^2/2), the vertical
    # one an acceleration (one: T), from the continuous model
    ax = float(model.A_c[3, 6])
    assert G.shape == (3, 3)
    assert G[0, 0].item() == pytest.approx(ax * 0.5) and G[2, 2].item() == pytest.approx(float(model.B_c[5, 2]))
    assert G[0, 1].item() == 0.0


def test_progress_term_penalises_only_slowing_along_the_route():
    from maicbf_env.learning.losses import progress_term

    G = torch.eye(2)
    wp = torch.tensor([[2.0, 0.0], [2.0, 0.0], [2.0, 0.0], [0.0, 0.0]])  # waypoint ahead on +x (last: reached)
    delta = torch.tensor([[-0.1, 0.0], [0.1, 0.0], [0.0, 0.3], [-0.1, 0.0]])
    out = progress_term(delta, wp, G, speed=0.2)
    # braking along the route costs |dv| / V; speeding up and steering sideways cost nothing; at the
    # waypoint itself there is no direction to slow along
    assert out.tolist() == pytest.approx([0.5, 0.0, 0.0, 0.0])


def test_progress_term_in_the_loss_skips_modified_samples_and_needs_its_gain():
    pol, obs, sw = _small_policy()
    u_nb = torch.zeros(obs.shape[0], sw.layout.n_neighbors, sw.n_input)
    cfg = ICBFLossConfig(w_deriv=0, w_safe=0, w_unsafe=0, w_goal=0, w_input=0, w_progress=1.0)
    with pytest.raises(ValueError, match="progress_gain"):
        icbf_loss(pol.controller, pol.certificate, pol.nominal, obs, u_nb, sw.layout, pol.A_c, pol.B_c, 0.1, cfg)
    kw = dict(progress_gain=pol.progress_gain, progress_speed=pol.progress_speed)
    with torch.no_grad():  # make the learned part brake hard against every agent's route
        pol.controller.head[-1].weight.zero_()
        pol.controller.head[-1].bias.copy_(torch.tensor([-1.0, -1.0, -1.0]))
    _, free = icbf_loss(
        pol.controller,
        pol.certificate,
        pol.nominal,
        obs,
        u_nb,
        sw.layout,
        pol.A_c,
        pol.B_c,
        0.1,
        cfg,
        modified=torch.zeros(obs.shape[0], dtype=torch.bool),
        **kw,
    )
    _, mod = icbf_loss(
        pol.controller,
        pol.certificate,
        pol.nominal,
        obs,
        u_nb,
        sw.layout,
        pol.A_c,
        pol.B_c,
        0.1,
        cfg,
        modified=torch.ones(obs.shape[0], dtype=torch.bool),
        **kw,
    )
    assert free["loss_progress"] > 0.0 and mod["loss_progress"] == 0.0


def test_init_from_continues_both_networks(tmp_path):
    base = _one_step_config()
    src = train(base, tmp_path / "a", progress=False)
    cont = train(
        MAICBFConfig(**{**base.__dict__, "init_from": str(tmp_path / "a" / "final.pt")}), tmp_path / "b", progress=False
    )  # batch > samples: no update, the nets are the source's
    for a, b in ((src.controller, cont.controller), (src.certificate, cont.certificate)):
        for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items()):
            assert ka == kb and torch.equal(va, vb)
    with pytest.raises(SystemExit):
        train_cli(["--steps", "2", "--zero-init", "--init-from", "x.pt", "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        train_cli(["--steps", "2", "--w-progress", "-1", "--out", str(tmp_path)])


def test_lateral_filter_term_imitates_steering_and_speeding_up_but_not_braking():
    from maicbf_env.learning.losses import lateral_filter_term

    G, wp = torch.eye(2), torch.tensor([[1.0, 0.0]] * 4)  # route along +x
    u = torch.tensor([[0.1, 0.0], [-0.1, 0.0], [0.0, 0.1], [0.1, 0.0]])
    uf = torch.zeros(4, 2)
    mod = torch.tensor([True, True, True, False])
    # the filter braked (proposal faster along the route): 0; it sped up: pulled; it steered: pulled;
    # it let the proposal pass: 0.  Units: (dv / V)^2 with V = 0.1
    assert lateral_filter_term(u, uf, mod, wp, G, 0.1).tolist() == pytest.approx([0.0, 1.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="filter_mode"):
        ICBFLossConfig(filter_mode="sideways")
