"""BenchMARL as a client: ``examples/benchmarl_task.py`` (a BenchMARL ``TaskClass`` for the swarm) run
through BenchMARL's own ``Experiment`` with MAPPO, IPPO (MLP) and MADDPG (GNN actor), raw and through
``ICBFSafetyWrapper``.

Needs the ``benchmarl`` extra (BenchMARL 1.5 pins ``torchrl<0.12``, so it lives in its own environment:
see docs/clients.md).  Without benchmarl the whole file is skipped.
"""

import importlib.util
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip(
    "benchmarl", reason="BenchMARL client tests need benchmarl: pip install -e '.[benchmarl]' (own venv)"
)
pytest.importorskip("torchrl", reason="BenchMARL client tests need torchrl (the benchmarl extra)")

pytestmark = [
    pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested"),
    pytest.mark.filterwarnings("ignore::DeprecationWarning"),
    pytest.mark.usefixtures("torch_one_thread"),
]

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "benchmarl_task.py"


@pytest.fixture(scope="module")
def task_module():
    # registered in sys.modules: BenchMARL pickles the task (config.pkl), so its class must be importable
    spec = importlib.util.spec_from_file_location("benchmarl_task", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["benchmarl_task"] = mod
    spec.loader.exec_module(mod)
    yield mod
    sys.modules.pop("benchmarl_task", None)


@pytest.mark.parametrize("safety", [False, True], ids=["raw", "filtered"])
def test_task_specs(task_module, safety):
    task = task_module.MAICBFSwarmTask("swarm", {"n_agents": 3, "world": "empty", "max_steps": 7, "safety": safety})
    env = task.get_env_fun(num_envs=1, continuous_actions=True, seed=0, device="cpu")()
    assert task.group_map(env) == {"agent": ["agent_0", "agent_1", "agent_2"]}
    assert task.max_steps(env) == 7
    obs = task.observation_spec(env)
    assert list(obs.keys(True, True)) == [("agent", "observation")]
    assert obs["agent", "observation"].shape == (3, env._env.unwrapped.swarm.obs_dim)
    assert task.state_spec(env)["state"].shape == env._env.unwrapped.state_space.shape
    info_keys = {k[-1] for k in task.info_spec(env).keys(True, True) if k[:2] == ("agent", "info")}
    assert {"cost", "cost_input", "collision_agent", "input_violation"} <= info_keys
    assert any(k.startswith("filter_") for k in info_keys) == safety
    assert task.action_spec(env)["agent", "action"].shape == (3, 3)
    with pytest.raises(ValueError, match="continuous actions only"):
        task.get_env_fun(num_envs=1, continuous_actions=False, seed=0, device="cpu")


@pytest.mark.slow
@pytest.mark.parametrize(
    "algorithm,safety,model",
    [("mappo", False, "mlp"), ("ippo", True, "mlp"), ("maddpg", True, "gnn")],
    ids=["mappo-raw-mlp", "ippo-filtered-mlp", "maddpg-filtered-gnn"],
)
def test_benchmarl_experiment_runs(task_module, tmp_path, algorithm, safety, model):
    if model == "gnn":
        pytest.importorskip("torch_geometric", reason="BenchMARL's GNN model needs torch_geometric")
    exp = task_module.experiment(
        algorithm,
        n_agents=4,
        iters=2,
        safety=safety,
        seed=0,
        max_steps=25,
        frames_per_batch=100,
        save_folder=str(tmp_path),
        model=model,
    )
    before = [p.detach().clone() for p in exp.policy.parameters()]
    exp.run()
    assert exp.n_iters_performed == 2 and exp.total_frames == 200
    assert any(not torch.equal(a, b) for a, b in zip(before, exp.policy.parameters())), "the policy did not train"
    scalars = {p.stem: p for p in tmp_path.rglob("scalars/*.csv")}
    # BenchMARL logs the per-agent infos itself: the safety signals and (filtered) the filter's report
    for key in (
        "collection_agent_info_cost",
        "collection_agent_info_input_violation",
        "collection_agent_reward_episode_reward_mean",
    ):
        assert key in scalars, f"{key} not logged; got {sorted(scalars)[:10]}..."
        assert len(scalars[key].read_text().strip().splitlines()) == 2  # one row per iteration
    assert ("collection_agent_info_filter_triggered" in scalars) == safety
    if safety:  # PPO's Box-wide samples are filtered to the input limits
        rows = scalars["collection_agent_info_input_violation"].read_text().split()
        assert all(float(r.split(",")[1]) == 0.0 for r in rows)
