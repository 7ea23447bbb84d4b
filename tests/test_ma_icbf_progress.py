"""MA-ICBF's filtered-progress objective (AWR on the filtered env): exploration, returns, weights, a run."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import maicbf_env
from maicbf_env.baselines.simple_policies import NominalPolicy
from maicbf_env.learning.ma_icbf import FilteredProgressConfig, MAICBFConfig, MAICBFPolicy, train_cli
from maicbf_env.learning.ma_icbf_progress import (
    awr_weights,
    exploration_residual,
    horizon_returns,
    segment_noise,
    train_progress,
)

torch.set_num_threads(1)


def _obs(n=12, world="maze"):
    env = maicbf_env.parallel_env(n_agents=n, world=world)
    obs, _ = env.reset(seed=3)
    return env, np.stack([obs[a] for a in env.possible_agents])


def test_exploration_residual_is_zero_without_exploration_and_is_keep_right_with_a_lateral_shift():
    env, obs = _obs()
    sw = env.unwrapped.swarm
    n = len(obs)
    e0 = exploration_residual(sw.model, sw.layout, obs, np.zeros(n), np.ones(n))
    assert np.abs(e0).max() < 1e-12
    # a constant lateral shift equals the nominal controller's keep-right lanes of the same size
    e = exploration_residual(sw.model, sw.layout, obs, np.full(n, 0.2), np.ones(n))
    k0 = NominalPolicy(env).act(obs)
    k1 = NominalPolicy(env, keep_right=0.2).act(obs)
    np.testing.assert_allclose(k0 + e, k1, atol=1e-12)
    # a faster cruise scales the saturation radius: agents far from their waypoint get a larger command
    ef = exploration_residual(sw.model, sw.layout, obs, np.zeros(n), np.full(n, 1.2))
    assert np.abs(ef).max() > 0


def test_exploration_residual_rejects_other_dynamics():
    env = maicbf_env.parallel_env(n_agents=4, world="empty", dynamics="double_integrator")
    obs, _ = env.reset(seed=0)
    o = np.stack([obs[a] for a in env.possible_agents])
    sw = env.unwrapped.swarm
    with pytest.raises(ValueError, match="quadrotor"):
        exploration_residual(sw.model, sw.layout, o, np.zeros(4), np.ones(4))


def test_segment_noise_is_piecewise_constant_and_in_range():
    sn = segment_noise(50, np.random.default_rng(0), 0.3, (0.7, 1.2), seg=(5, 5), quiet=0.25)
    lat0 = sn.step()[0].copy()
    for _ in range(4):
        lat, speed = sn.step()
        np.testing.assert_array_equal(lat, lat0)  # same segment
    lat, speed = sn.step()  # new segment
    assert np.abs(lat).max() <= 0.3 and speed.min() >= 0.7 and speed.max() <= 1.2
    assert (lat == 0).any() and (speed[lat == 0] == 1.0).all()  # quiet segments: no exploration


def test_horizon_returns_sum_progress_minus_corrections_over_the_window():
    prog = np.arange(10, dtype=float)[:, None] * np.ones((1, 2))
    corr = np.ones((10, 2))
    R = horizon_returns(prog, corr, 3, 0.5)
    assert R.shape == (8, 2)
    assert R[0, 0] == pytest.approx(0 + 1 + 2 - 1.5)
    assert R[7, 1] == pytest.approx(7 + 8 + 9 - 1.5)


def test_awr_weights_favour_higher_advantage_and_are_clipped():
    adv = np.array([-2.0, 0.0, 2.0, 50.0])
    w = awr_weights(adv, beta=1.0, clip=20.0)
    assert np.all(np.diff(w) >= 0) and w.mean() == pytest.approx(1.0)
    raw = np.minimum(np.exp(adv / adv.std()), 20.0)
    np.testing.assert_allclose(w, raw / raw.mean())


def test_a_tiny_filtered_progress_run_writes_a_loadable_checkpoint_and_its_log(tmp_path):
    cfg = MAICBFConfig(
        agents=8,
        world="maze",
        steps=60,
        episode_steps=30,
        eval_every=30,
        eval_steps=10,
        eval_seeds=1,
        point_hidden=(8, 16),
        hidden=(16,),
        objective="filtered-progress",
        filtered_progress=FilteredProgressConfig(horizon=10, fit_steps=3),
        seed=0,
    )
    pol = train_progress(cfg, tmp_path, progress=False)
    assert (tmp_path / "final.pt").is_file() and (tmp_path / "log.csv").is_file()
    loaded = MAICBFPolicy.from_checkpoint(tmp_path / "final.pt")
    assert loaded.cfg.objective == "filtered-progress" and loaded.cfg.filtered_progress.horizon == 10
    env, obs = _obs(8)
    np.testing.assert_allclose(loaded.act(obs), pol.act(obs), atol=1e-6)
    text = (tmp_path / "log.csv").read_text()
    assert "ret_mean" in text and "eval_mpc_icbf_triggers" in text
    with pytest.raises(ValueError, match="resume"):
        train_progress(cfg, tmp_path, resume=True, progress=False)


def test_cli_checks_the_filtered_progress_options(tmp_path):
    base = ["--objective", "filtered-progress", "--out", str(tmp_path), "--steps", "10"]
    with pytest.raises(SystemExit):
        train_cli(base + ["--fp-speed", "1.2", "0.7"])
    with pytest.raises(SystemExit):
        train_cli(base + ["--fp-lat", "-0.1"])
    with pytest.raises(SystemExit):
        train_cli(base + ["--fp-horizon", "100", "--episode-steps", "50"])


def test_a_swarm_snapshot_is_independent_and_continues_identically():
    # the paired branches rest on this: deepcopy(env + filter) replays the same episode and never
    # touches the original's state
    import copy

    from maicbf_env.policies import make
    from maicbf_env.wrappers import FilterConfig, ICBFSafetyWrapper

    env = ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=24, world="maze"), config=FilterConfig())
    o, _ = env.reset(seed=2)
    pol = make("nominal", env)
    obs = np.stack([o[a] for a in env.unwrapped.possible_agents])
    for _ in range(10):
        obs = env.step_array(pol.act(obs)).obs
    snap = copy.deepcopy(env)
    assert snap.unwrapped.command_filter.__self__ is snap  # the copy filters with its own filter
    before = env.unwrapped.swarm.state.copy()
    o2 = obs
    for _ in range(15):
        o2 = snap.step_array(pol.act(o2)).obs
    np.testing.assert_array_equal(env.unwrapped.swarm.state, before)
    o1 = obs
    for _ in range(15):
        o1 = env.step_array(pol.act(o1)).obs
    np.testing.assert_array_equal(o1, o2)


def test_a_tiny_paired_run_learns_from_mirrored_branches(tmp_path):
    cfg = MAICBFConfig(
        agents=10,
        world="maze",
        steps=80,
        episode_steps=40,
        eval_every=80,
        eval_steps=10,
        eval_seeds=1,
        point_hidden=(8, 16),
        hidden=(16,),
        objective="filtered-progress",
        filtered_progress=FilteredProgressConfig(horizon=10, fit_steps=3, paired=True, probe_frac=0.3),
        seed=1,
    )
    train_progress(cfg, tmp_path, progress=False)
    rows = (tmp_path / "log.csv").read_text().splitlines()
    head = rows[0].split(",")
    assert "adv_abs_mean" in head and len(rows) == 4  # header, step 0, 2 rounds
    last = dict(zip(head, rows[-1].split(",")))
    assert int(last["step"]) == 80 and float(last["samples"]) > 0
    assert MAICBFPolicy.from_checkpoint(tmp_path / "final.pt").cfg.filtered_progress.paired is True
