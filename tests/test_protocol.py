"""The paper's protocol: cells that end once every agent has arrived, and the --protocol paper grid."""

from maicbf_env import compare
from maicbf_env.runner import rollout


def test_until_arrived_ends_the_episode_and_batches_agree():
    opts = {"n_agents": 4, "world": "empty", "max_steps": 3000}
    single = [rollout(opts, "nominal", seed=s, until_arrived=True) for s in (0, 1, 2)]
    assert all(r.metrics["reach_rate"] == 1.0 and r.steps < 3000 for r in single)
    full = rollout(opts, "nominal", seed=0)
    assert full.steps == 3000 and single[0].steps < full.steps
    batch = rollout(opts, "nominal", seed=0, num_envs=3, until_arrived=True)
    for a, b in zip(single, batch):
        assert a.steps == b.steps
        drop = ("controller_ms_per_step", "controller_ms_per_agent_step")
        assert {k: v for k, v in a.metrics.items() if k not in drop} == \
            {k: v for k, v in b.metrics.items() if k not in drop}


def test_protocol_paper_grid(capsys):
    args = compare.build_parser().parse_args(["--protocol", "paper", "--generalization", "off"])
    grid = compare.grid_from_args(args)
    cells = grid.cells()
    # 8 methods x 3 worlds x 9 sizes x 5 seeds x filter on/off, NN+MPC only filtered
    assert len(cells) == 2025
    assert all(c.until_arrived and c.steps is None for c in cells)
    assert {c.n_agents for c in cells} == {4, 8, 16, 32, 64, 128, 256, 512, 1024}
    assert compare.main(["--protocol", "paper", "--generalization", "off", "--dry-run"]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == "2025 cells"
