"""MA-ICBF's joint training on vector_env (E scenes per training step, filtered in one call)."""

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from maicbf_env.learning.checkpoint import CheckpointError
from maicbf_env.learning.ma_icbf import MAICBFConfig, load_policy
from maicbf_env.learning.ma_icbf_vector import _neighbour_inputs, main, train_vector

torch.set_num_threads(1)


def test_neighbour_inputs_pad_absent_rows_with_zeros():
    u = np.arange(6, dtype=float).reshape(3, 2)
    idx = np.array([[1, 3], [0, 2], [3, 3]])  # 3 = absent (R)
    got = _neighbour_inputs(3, u, idx)
    assert np.array_equal(got[0], [[2, 3], [0, 0]]) and np.array_equal(got[1], [[0, 1], [4, 5]])
    assert not got[2].any()


def test_a_tiny_vector_run_trains_both_networks_and_writes_a_loadable_checkpoint(tmp_path):
    cfg = MAICBFConfig(
        agents=4,
        world="empty",
        steps=30,
        batch=32,
        update_every=1,
        eval_every=15,
        episode_steps=20,
        collect_safety="mpc-icbf",
        point_hidden=(8, 16),
        hidden=(16,),
        area_size=4.0,
    )
    pol = train_vector(cfg, tmp_path, num_envs=3, progress=False)
    rows = (tmp_path / "log.csv").read_text().splitlines()
    assert len(rows) == 3 and "loss_deriv" in rows[0] and "frac_filter_modified" in rows[0]
    back = load_policy(path=tmp_path / "final.pt")
    assert back.extra["scenes"] == 3 and back.extra["agent_samples"] == 30 * 3 * 4
    for a, b in zip(pol.parameters(), back.parameters()):
        assert torch.equal(a, b)
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError):
        load_policy(path=tmp_path / "bad.pt")


def test_cli_rejects_bad_sizes(tmp_path):
    with pytest.raises(SystemExit):
        main(["--envs", "0", "--out", str(tmp_path)])


def test_the_controller_activation_is_an_option_stored_in_the_checkpoint(tmp_path):
    """activation="tanh" builds Tanh hidden layers (same parameter layout as relu), the log reports
    how many of the last hidden units respond, and the checkpoint restores the activation; an
    unknown activation is refused by the config, from Python and from the command line alike."""
    cfg = MAICBFConfig(
        agents=4,
        world="empty",
        steps=20,
        batch=32,
        update_every=1,
        eval_every=10,
        episode_steps=20,
        collect_safety="mpc-icbf",
        point_hidden=(8, 16),
        hidden=(16, 16),
        area_size=4.0,
        activation="tanh",
    )
    pol = train_vector(cfg, tmp_path, num_envs=2, progress=False)
    assert any(isinstance(m, torch.nn.Tanh) for m in pol.controller.head)
    header, *rows = (tmp_path / "log.csv").read_text().splitlines()
    col = header.split(",").index("head_units_alive")
    assert all(0.0 <= float(r.split(",")[col]) <= 1.0 for r in rows)
    back = load_policy(path=tmp_path / "final.pt")
    assert back.cfg.activation == "tanh" and any(isinstance(m, torch.nn.Tanh) for m in back.controller.head)
    archived = Path(__file__).resolve().parents[1] / "benchmarks/results/archive/checkpoints/ma-icbf_maze_m8_9k.pt"
    assert load_policy(path=archived).cfg.activation == "relu"  # checkpoints from before the option: relu
    for m in (4, 8, 16):  # the shipped ones (70,000 vector-env steps)
        assert load_policy(m=m).cfg.activation == "tanh"
    with pytest.raises(ValueError, match="activation"):
        MAICBFConfig(activation="sigmoid")
    with pytest.raises(SystemExit):
        main(["--activation", "sigmoid", "--out", str(tmp_path)])
