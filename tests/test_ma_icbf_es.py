"""MA-ICBF's ES objective (evolution strategies on the swarm's progress through the filter)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import maicbf_env
from maicbf_env.learning.ma_icbf import ESConfig, MAICBFConfig, MAICBFPolicy, train_cli
from maicbf_env.learning.ma_icbf_es import centred_ranks, es_gradient, es_parameters, swarm_fitness, train_es
from maicbf_env.wrappers import ICBFSafetyWrapper

torch.set_num_threads(1)


def test_centred_ranks_span_minus_half_to_half_in_fitness_order():
    r = centred_ranks(np.array([3.0, -10.0, 100.0, 0.5]))
    np.testing.assert_allclose(r, [1 / 6, -0.5, 0.5, -1 / 6])
    assert centred_ranks(np.array([1.0])).tolist() == [0.0]


def test_es_gradient_points_uphill_on_a_known_fitness():
    # F(theta) = -||theta - target||^2: the estimate must align with the true gradient
    rng = np.random.default_rng(0)
    target, theta, sigma = np.array([1.0, -2.0, 0.5]), np.zeros(3), 0.1
    eps = rng.standard_normal((200, 3))
    f = lambda x: -np.sum((x - target) ** 2, axis=-1)  # noqa: E731
    g = es_gradient(eps, f(theta + sigma * eps), f(theta - sigma * eps), sigma)
    true = 2 * (target - theta)
    assert g @ true / (np.linalg.norm(g) * np.linalg.norm(true)) > 0.95


def test_es_parameters_selects_the_layers_and_rejects_unknown_names():
    env = maicbf_env.parallel_env(n_agents=4, world="maze")
    sw = env.unwrapped.swarm
    pol = MAICBFPolicy(sw.layout, sw.model, MAICBFConfig(point_hidden=(8, 16), hidden=(16,)), sw.config.agent_radius)
    last = es_parameters(pol.controller, "last")
    assert [tuple(p.shape) for p in last] == [(3, 16), (3,)]
    assert sum(p.numel() for p in es_parameters(pol.controller, "head")) < sum(
        p.numel() for p in es_parameters(pol.controller, "all")
    )
    with pytest.raises(ValueError, match="es_params"):
        es_parameters(pol.controller, "first")


def test_swarm_fitness_is_progress_minus_the_trigger_cost_and_repeats_on_the_same_seed():
    env = ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=8, world="maze", max_steps=100))
    sw = env.unwrapped.swarm
    pol = MAICBFPolicy(sw.layout, sw.model, MAICBFConfig(point_hidden=(8, 16), hidden=(16,)), sw.config.agent_radius)
    with torch.no_grad():  # delta = 0: u = k(x)
        pol.controller.head[-1].weight.zero_()
        pol.controller.head[-1].bias.zero_()
    a = swarm_fitness(env, pol, [3], horizon=40, w_trigger=2.0)
    b = swarm_fitness(env, pol, [3], horizon=40, w_trigger=2.0)
    assert a == b  # common random numbers: the same seed, the same episode
    assert 0.0 < a["progress"] <= 1.0 + 1e-9  # k(x) moves towards the goals, never above the envelope speed
    assert a["fitness"] == pytest.approx(a["progress"] - 2.0 * a["trigger_rate"])


def test_a_tiny_es_run_starts_at_k_of_x_moves_theta_and_writes_a_loadable_checkpoint(tmp_path):
    cfg = MAICBFConfig(
        agents=8,
        world="maze",
        steps=2 * 2 * 1 * 20 * 2,
        eval_every=10**6,
        eval_steps=10,
        eval_seeds=1,
        point_hidden=(8, 16),
        hidden=(16,),
        objective="es",
        es=ESConfig(pairs=2, seeds=1, horizon=20),
        seed=0,
    )
    pol = train_es(cfg, tmp_path, progress=False)
    text = (tmp_path / "log.csv").read_text()
    assert "fitness_mean" in text and "eval_mpc_icbf_triggers" in text
    start = MAICBFPolicy.from_checkpoint(tmp_path / "step_0.pt")
    assert float(start.controller.head[-1].weight.detach().abs().sum()) == 0.0  # generation 0 is k(x)
    assert float(pol.controller.head[-1].weight.detach().abs().sum()) > 0.0  # two Adam steps moved it
    loaded = MAICBFPolicy.from_checkpoint(tmp_path / "final.pt")
    assert loaded.cfg.objective == "es" and loaded.cfg.es.pairs == 2
    env = maicbf_env.parallel_env(n_agents=8, world="maze")
    o, _ = env.reset(seed=1)
    obs = np.stack([o[a] for a in env.possible_agents])
    np.testing.assert_allclose(loaded.act(obs), pol.act(obs), atol=1e-6)
    with pytest.raises(ValueError, match="resume"):
        train_es(cfg, tmp_path, resume=True, progress=False)


def test_cli_checks_the_es_options(tmp_path):
    base = ["--objective", "es", "--out", str(tmp_path), "--steps", "10"]
    with pytest.raises(SystemExit):
        train_cli(base + ["--es-w-trigger", "-1"])
    with pytest.raises(SystemExit):
        train_cli(base + ["--es-params", "first"])
    with pytest.raises(SystemExit):  # zero-init with init-from is for ES only
        train_cli(["--out", str(tmp_path), "--steps", "10", "--zero-init", "--init-from", "x.pt"])


def test_against_a_reference_only_the_excess_filter_work_costs():
    env = ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=8, world="maze", max_steps=100))
    from maicbf_env.policies import make

    nominal = make("nominal", env)
    own = swarm_fitness(env, nominal, [3], horizon=40, w_trigger=10.0, w_modified=10.0)
    same = swarm_fitness(env, nominal, [3], horizon=40, w_trigger=10.0, w_modified=10.0, reference=own)
    assert same["fitness"] == pytest.approx(same["progress"])  # no more filter work than itself: no cost
    stricter = dict(own, trigger_rate=own["trigger_rate"] - 0.01, modified_rate=own["modified_rate"] - 0.02)
    f = swarm_fitness(env, nominal, [3], horizon=40, w_trigger=10.0, w_modified=10.0, reference=stricter)
    assert f["fitness"] == pytest.approx(f["progress"] - 10.0 * 0.01 - 10.0 * 0.02)


def test_a_tiny_es_run_against_k_of_x_logs_the_gain_over_it(tmp_path):
    cfg = MAICBFConfig(
        agents=8,
        world="maze",
        steps=(2 * 2 + 1) * 20,
        eval_every=10**6,
        eval_steps=10,
        eval_seeds=1,
        point_hidden=(8, 16),
        hidden=(16,),
        objective="es",
        es=ESConfig(pairs=2, seeds=1, horizon=20, reference="nominal", w_trigger=10.0, w_modified=10.0),
        seed=0,
    )
    train_es(cfg, tmp_path, progress=False)
    head, row = (tmp_path / "log.csv").read_text().splitlines()[:3:2]
    cols = dict(zip(head.split(","), row.split(",")))
    assert cols["generation"] == "1" and float(cols["ref_progress"]) > 0
    assert float(cols["progress_gain"]) == pytest.approx(float(cols["progress_mean"]) - float(cols["ref_progress"]))
    with pytest.raises(ValueError, match="ESConfig.reference"):
        ESConfig(reference="greedy")
    cfg.es.reference = "greedy"  # changed after construction: training still refuses it
    with pytest.raises(ValueError, match="es.reference"):
        train_es(cfg, tmp_path / "x", progress=False)
