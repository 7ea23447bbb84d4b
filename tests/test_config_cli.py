"""The trainers' options are defined once, as dataclass fields: the command line is generated from them
(maicbf_env/config_cli.py), a bad value gets the same message from Python and from the command line,
every field is an option, and configs round-trip through dicts (old flat checkpoint dicts included)."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from maicbf_env.baselines import gcbf, macbf, pic, pic_residual
from maicbf_env.baselines.gcbf_model import GcbfConfig
from maicbf_env.baselines.informarl import InforMARLConfig
from maicbf_env.baselines.macbf import MacbfConfig
from maicbf_env.baselines.mappo import MAPPOConfig
from maicbf_env.config_cli import (
    add_config_arguments,
    build_config,
    config_leaves,
    flag_of,
    from_dict,
    group,
    option,
    positive,
    require,
    to_dict,
)
from maicbf_env.learning import ma_icbf_cli, ma_icbf_vector, ppo_cli
from maicbf_env.learning.losses import ICBFLossConfig
from maicbf_env.learning.ma_icbf import ConventionConfig, ESConfig, FilteredProgressConfig, MAICBFConfig, train_cli
from maicbf_env.learning.ma_icbf_config import LEGACY_KEYS
from maicbf_env.learning.ppo_config import LEGACY_KEYS as PPO_LEGACY_KEYS
from maicbf_env.learning.ppo_config import EnvRewardConfig, TaskRewardConfig

ROOT = Path(__file__).resolve().parents[1]


def _python_error(make) -> str:
    with pytest.raises(ValueError) as err:
        make()
    return str(err.value)


def _cli_error(run, argv, capsys) -> str:
    with pytest.raises(SystemExit) as ex:
        run(argv)
    assert ex.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert ": error: " in err
    return err.split(": error: ", 1)[1]


def _mappo_cli(argv):
    from maicbf_env.baselines.mappo import train_cli as mappo_cli

    return mappo_cli(argv)


def _informarl_cli(argv):
    from maicbf_env.baselines.informarl import train_cli as informarl_cli

    return informarl_cli(argv)


SAME_ERROR = [
    (train_cli, ["--agents", "0"], lambda: MAICBFConfig(agents=0)),
    (train_cli, ["--objective", "sideways"], lambda: MAICBFConfig(objective="sideways")),
    (train_cli, ["--hidden", "16", "0"], lambda: MAICBFConfig(hidden=(16, 0))),
    (train_cli, ["--w-goal", "-0.1"], lambda: MAICBFConfig(loss=ICBFLossConfig(w_goal=-0.1))),
    (train_cli, ["--filter-mode", "sideways"], lambda: ICBFLossConfig(filter_mode="sideways")),
    (train_cli, ["--es-sigma", "-1"], lambda: MAICBFConfig(es=ESConfig(sigma=-1.0))),
    (train_cli, ["--es-params", "first"], lambda: ESConfig(params="first")),
    (train_cli, ["--fp-probe-frac", "1.5"], lambda: FilteredProgressConfig(probe_frac=1.5)),
    (train_cli, ["--fp-speed", "1.2", "0.7"], lambda: FilteredProgressConfig(speed=(1.2, 0.7))),
    (train_cli, ["--convention-harmonics", "0"], lambda: ConventionConfig(harmonics=0)),
    (train_cli, ["--convention-init-std", "-0.1"], lambda: ConventionConfig(init_std=-0.1)),
    # cross-field rules
    (train_cli, ["--w-filter", "1"], lambda: MAICBFConfig(loss=ICBFLossConfig(w_filter=1.0))),
    (train_cli, ["--convention", "altitude"], lambda: MAICBFConfig(convention=ConventionConfig(kind="altitude"))),
    (
        train_cli,
        ["--objective", "es", "--es-params", "convention"],
        lambda: MAICBFConfig(objective="es", es=ESConfig(params="convention")),
    ),
    (
        train_cli,
        ["--objective", "es", "--convention", "spread", "--dynamics", "double_integrator"],
        lambda: MAICBFConfig(objective="es", dynamics="double_integrator", convention=ConventionConfig(kind="spread")),
    ),
    (
        train_cli,
        ["--objective", "filtered-progress", "--fp-horizon", "100", "--episode-steps", "50"],
        lambda: MAICBFConfig(
            objective="filtered-progress", episode_steps=50, filtered_progress=FilteredProgressConfig(horizon=100)
        ),
    ),
    (train_cli, ["--zero-init", "--init-from", "x.pt"], lambda: MAICBFConfig(zero_init=True, init_from="x.pt")),
    (ma_icbf_vector.main, ["--buffer", "0"], lambda: MAICBFConfig(buffer=0)),
    (_mappo_cli, ["--gamma", "1.5"], lambda: MAPPOConfig(gamma=1.5)),
    (_mappo_cli, ["--envs", "0"], lambda: MAPPOConfig(n_envs=0)),
    (_mappo_cli, ["--world", "forest"], lambda: MAPPOConfig(world="forest")),
    (_mappo_cli, ["--entropy", "-1"], lambda: MAPPOConfig(entropy_coef=-1.0)),
    (_mappo_cli, ["--goal-reward", "-1"], lambda: MAPPOConfig(task_reward=TaskRewardConfig(goal_reward=-1.0))),
    (_mappo_cli, ["--collision-margin", "-0.1"], lambda: EnvRewardConfig(collision_margin=-0.1)),
    (
        _informarl_cli,
        ["--no-gnn-average-heads", "--gnn-dim", "16", "--gnn-heads", "3"],
        lambda: InforMARLConfig(gnn_average_heads=False, gnn_dim=16, gnn_heads=3),
    ),
    (pic.train_cli, ["--gamma", "1"], lambda: pic.PICConfig(gamma=1.0)),
    (pic.train_cli, ["--tau", "1.5"], lambda: pic.PICConfig(tau=1.5)),
    (pic.train_cli, ["--pool", "sum"], lambda: pic.PICConfig(pool="sum")),
    (pic.train_cli, ["--envs", "0"], lambda: pic.PICConfig(n_envs=0)),
    (pic.train_cli, ["--noise-scale", "-0.1"], lambda: pic.PICConfig(noise_scale=-0.1)),
    (pic.train_cli, ["--snapshot-every", "-1"], lambda: pic.PICConfig(snapshot_every=-1)),
    (pic_residual.train_cli, ["--agents", "1"], lambda: pic_residual.PICConfig(n_agents=1)),
    (pic_residual.train_cli, ["--world", "paper_maze"], lambda: pic_residual.PICConfig(world="paper_maze")),
    (pic_residual.train_cli, ["--action", "sideways"], lambda: pic_residual.PICConfig(action="sideways")),
    (pic_residual.train_cli, ["--actor-update", "all"], lambda: pic_residual.PICConfig(actor_update="all")),
    (pic_residual.train_cli, ["--noise", "-1"], lambda: pic_residual.PICConfig(noise_scale=-1.0)),
    (pic_residual.train_cli, ["--updates", "0"], lambda: pic_residual.PICConfig(actor_updates=0)),
    (
        pic_residual.train_cli,
        ["--collision-penalty", "-1"],
        lambda: pic_residual.PICConfig(train_collision_penalty=-1.0),
    ),
    (pic_residual.train_cli, ["--actor-delay", "-5"], lambda: pic_residual.PICConfig(actor_delay=-5)),
    (macbf.train_cli, ["--lr", "0"], lambda: MacbfConfig(lr=0.0)),
    (macbf.train_cli, ["--world", "city"], lambda: MacbfConfig(world="city")),
    (macbf.train_cli, ["--action-units", "newtons"], lambda: MacbfConfig(action_units="newtons")),
    (
        macbf.train_cli,
        ["--danger-ratio", "2", "--safe-ratio", "1.5"],
        lambda: MacbfConfig(danger_ratio=2.0, safe_ratio=1.5),
    ),
    (macbf.train_cli, ["--weights", "1", "2"], lambda: MacbfConfig(weights=(1.0, 2.0))),
    (gcbf.train_cli, ["--explore-start", "1.5"], lambda: GcbfConfig(explore_start=1.5)),
    (gcbf.train_cli, ["--inner-iter", "0"], lambda: GcbfConfig(inner_iter=0)),
    (gcbf.train_cli, ["--warn-agent", "1.5"], lambda: GcbfConfig(warn_agent=1.5)),
    (gcbf.train_cli, ["--action-units", "newtons"], lambda: GcbfConfig(action_units="newtons")),
]


@pytest.mark.parametrize("run,argv,make", SAME_ERROR, ids=[" ".join(a) for _, a, _ in SAME_ERROR])
def test_the_same_bad_value_gets_the_same_message_from_python_and_the_command_line(run, argv, make, capsys, tmp_path):
    expected = _python_error(make)
    assert _cli_error(run, [*argv, "--out", str(tmp_path)], capsys) == expected
    assert not any(tmp_path.iterdir())  # refused before anything ran


PARSERS = [
    ("ma-icbf", ma_icbf_cli.parser(), MAICBFConfig, None),
    ("ma-icbf vector", ma_icbf_vector.parser(), MAICBFConfig, ma_icbf_vector.OPTIONS_USED),
    ("mappo", ppo_cli.parser("mappo", MAPPOConfig), MAPPOConfig, None),
    ("informarl", ppo_cli.parser("informarl", InforMARLConfig), InforMARLConfig, None),
    ("pic", pic.parser(), pic.PICConfig, None),
    ("pic-residual", pic_residual.parser(), pic_residual.PICConfig, None),
    ("macbf", macbf.parser(), MacbfConfig, None),
    ("gcbf", gcbf.parser(), GcbfConfig, None),
]


@pytest.mark.parametrize("name,parser,cls,include", PARSERS, ids=[p[0] for p in PARSERS])
def test_every_field_is_an_option_with_its_help(name, parser, cls, include):
    text = parser.format_help()
    leaves = config_leaves(cls)
    if include is not None:
        leaves = [lf for lf in leaves if any(lf.key == k or lf.key.startswith(k + ".") for k in include)]
    assert leaves
    for lf in leaves:
        flag = flag_of(lf.cls, lf.field.name)
        assert flag in text, f"{name}: {lf.key} ({flag}) missing from --help"
        assert lf.field.metadata["maicbf_cli"]["help"], f"{lf.key} has no help text"


def test_the_flags_the_docs_use_keep_their_names():
    flags = {flag_of(lf.cls, lf.field.name) for lf in config_leaves(MAICBFConfig)}
    assert {
        "--w-filter",
        "--w-goal-free",
        "--collect-safety",
        "--es-w-trigger",
        "--es-sigma",
        "--es-params",
        "--fp-speed",
        "--fp-paired",
        "--convention",
        "--convention-goal-heading",
        "--init-certificate",
        "--zero-init",
        "--eval-every",
        "--area-size",
    } <= flags
    ppo = {flag_of(lf.cls, lf.field.name) for lf in config_leaves(InforMARLConfig)}
    ppo |= {a for lf in config_leaves(InforMARLConfig) for a in lf.field.metadata["maicbf_cli"]["aliases"]}
    assert {
        "--agents",
        "--steps",
        "--envs",
        "--entropy",
        "--collision-penalty",
        "--goal-reward",
        "--action",
        "--cap-progress",
        "--lr-decay",
        "--snapshot-every",
        "--task-collision-penalty",
        "--reward",
    } <= ppo


def test_the_command_line_defaults_are_the_config_defaults():
    p = ma_icbf_cli.parser()
    a = p.parse_args([])
    assert build_config(MAICBFConfig, a, p, overrides={"eval_every": 5000}) == MAICBFConfig()
    p = ppo_cli.parser("informarl", InforMARLConfig)
    a = p.parse_args([])
    assert build_config(InforMARLConfig, a, p, overrides={"eval_agents": 8}) == InforMARLConfig()
    p = ppo_cli.parser("mappo", MAPPOConfig)
    cfg = build_config(
        MAPPOConfig,
        p.parse_args(["--action", "residual", "--agents", "4", "--cap-progress"]),
        p,
        overrides={"eval_agents": 4},
    )
    assert cfg.residual is True and cfg.n_agents == 4 and cfg.env_reward.cap_progress is True
    cfg = build_config(
        MAPPOConfig, p.parse_args(["--goal-reward", "2", "--collision-penalty", "3"]), p, overrides={"eval_agents": 8}
    )  # the older flag names
    assert cfg.task_reward.goal_reward == 2.0 and cfg.env_reward.collision_penalty == 3.0


def test_nested_options_reach_their_groups():
    p = ma_icbf_cli.parser()
    a = p.parse_args(
        [
            "--objective",
            "es",
            "--es-sigma",
            "0.05",
            "--convention",
            "spread",
            "--es-params",
            "convention",
            "--fp-speed",
            "0.9",
            "1.1",
            "--w-goal",
            "0.2",
            "--hidden",
            "16",
            "8",
            "--convention-bounds",
            "0.5",
            "2.5",
        ]
    )
    cfg = build_config(MAICBFConfig, a, p, overrides={"eval_every": 10})
    assert cfg.es.sigma == 0.05 and cfg.convention.kind == "spread" and cfg.es.params == "convention"
    assert cfg.filtered_progress.speed == (0.9, 1.1) and cfg.loss.w_goal == 0.2 and cfg.hidden == (16, 8)
    assert cfg.convention.bounds == (0.5, 2.5)


def test_config_dict_config_round_trip():
    cfg = MAICBFConfig(
        agents=8,
        objective="es",
        hidden=(16,),
        area_size=4.0,
        loss=ICBFLossConfig(w_goal=0.3),
        es=ESConfig(sigma=0.05, reference="nominal"),
        filtered_progress=FilteredProgressConfig(speed=(0.9, 1.2)),
        convention=ConventionConfig(kind="spread", bounds=(0.3, 2.78), band=(0.5, 1.5)),
    )
    d = json.loads(json.dumps(cfg.as_dict()))  # as a checkpoint's JSON stores it
    assert d["es"]["sigma"] == 0.05 and d["convention"]["kind"] == "spread"
    assert MAICBFConfig.from_dict(d) == cfg
    for c in (
        MAPPOConfig(n_agents=3, residual=True),
        InforMARLConfig(gnn_heads=2, reward="env", env_reward=EnvRewardConfig(cap_progress=True)),
    ):
        d = json.loads(json.dumps(asdict(c)))
        assert from_dict(type(c), d) == c and type(c).from_dict(d) == c


@pytest.mark.parametrize("method", ["mappo", "informarl"])
def test_old_flat_ppo_dicts_load_into_the_reward_groups(method):
    cls = MAPPOConfig if method == "mappo" else InforMARLConfig
    metas = sorted((ROOT / "maicbf_env" / "checkpoints").glob(f"{method}*.json"))
    assert metas
    for meta in metas:
        flat = json.loads(meta.read_text())["config"]
        cfg = cls.from_dict(flat)
        nested = cfg.as_dict()
        for key, value in flat.items():
            if key in PPO_LEGACY_KEYS:
                group_, name = PPO_LEGACY_KEYS[key].split(".")
                assert nested[group_][name] == value, (meta.name, key)
            else:
                assert nested[key] == value, (meta.name, key)


def test_old_flat_dicts_load_into_the_groups():
    metas = sorted((ROOT / "maicbf_env" / "checkpoints").glob("ma-icbf_*.json"))
    assert len(metas) >= 6
    fields_top = {lf.path[0] for lf in config_leaves(MAICBFConfig)}
    for meta in metas:
        flat = json.loads(meta.read_text())["config"]["train"]
        cfg = MAICBFConfig.from_dict(flat)
        nested = cfg.as_dict()
        if isinstance(flat.get("es"), dict):  # saved with the nested config already: a plain round trip
            assert json.loads(json.dumps(nested)) == flat, meta.name
            continue
        for key, value in flat.items():
            if key in ("fp_speed_lo", "fp_speed_hi"):
                assert nested["filtered_progress"]["speed"][key == "fp_speed_hi"] == value
            elif key in LEGACY_KEYS and not isinstance(value, dict):  # a flat key (a nested group stays)
                group_, name = LEGACY_KEYS[key].split(".")
                assert nested[group_][name] == value, (meta.name, key)
            else:
                assert key in fields_top, f"{meta.name}: stored key {key!r} would be dropped"
                if isinstance(value, dict):  # an older loss dict: its keys kept, newer ones at their defaults
                    assert {k: nested[key][k] for k in value} == value, (meta.name, key)
                else:
                    assert nested[key] == value, (meta.name, key)
    m64 = MAICBFConfig.from_dict(
        json.loads((ROOT / "maicbf_env/checkpoints/ma-icbf_maze_m64.json").read_text())["config"]["train"]
    )
    assert m64.convention.kind == "spread" and m64.convention.band == (0.5, 1.5) and m64.es.params == "convention"
    # a partly flat, partly nested dict: the nested value wins
    assert MAICBFConfig.from_dict({"es_sigma": 0.1, "es": {"sigma": 0.3}}).es.sigma == 0.3


BASELINE_CONFIGS = [
    ("pic_*.json", pic.PICConfig, "train"),
    ("pic-residual_*.json", pic_residual.PICConfig, "train"),
    ("macbf_*.json", MacbfConfig, None),
    ("gcbf_*.json", GcbfConfig, None),
]


@pytest.mark.parametrize("pattern,cls,key", BASELINE_CONFIGS, ids=[c[0] for c in BASELINE_CONFIGS])
def test_the_shipped_baseline_configs_load_unchanged(pattern, cls, key):
    metas = sorted((ROOT / "maicbf_env" / "checkpoints").glob(pattern))
    assert metas
    names = {lf.key for lf in config_leaves(cls)} | {"out"}
    for meta in metas:
        stored = json.loads(meta.read_text())["config"]
        stored = stored[key] if key else stored
        cfg = from_dict(cls, stored)
        if hasattr(cls, "from_dict"):
            assert cls.from_dict(stored) == cfg
        again = to_dict(cfg)
        for k, v in stored.items():
            assert k in names, f"{meta.name}: stored key {k!r} is no option"
            assert again[k] == v, (meta.name, k)


@pytest.mark.parametrize(
    "name,make_parser,cls,argv,expected",
    [
        (
            "pic",
            pic.parser,
            pic.PICConfig,
            ["--agents", "4", "--envs", "2", "--no-lr-decay", "--noise", "ou"],
            dict(n_agents=4, n_envs=2, lr_decay=False, noise="ou"),
        ),
        (
            "pic-residual",
            pic_residual.parser,
            pic_residual.PICConfig,
            [
                "--n-envs",
                "2",
                "--max-steps",
                "40",
                "--updates",
                "3",
                "--noise",
                "0.1",
                "--collision-penalty",
                "3",
                "--cap-progress",
                "--eval-seeds",
                "1000",
                "1001",
                "1002",
                "--action",
                "velocity_residual",
                "--keep-best",
            ],
            dict(
                n_envs=2,
                max_steps=40,
                actor_updates=3,
                noise_scale=0.1,
                train_collision_penalty=3.0,
                cap_progress=True,
                eval_seeds=(1000, 1001, 1002),
                action="velocity_residual",
                keep_best=True,
            ),
        ),
        (
            "macbf",
            macbf.parser,
            MacbfConfig,
            ["--agents", "6", "--envs", "2", "--action-units", "physical", "--accum-steps", "5"],
            dict(n_agents=6, n_envs=2, action_units="physical", accum_steps=5),
        ),
        (
            "gcbf",
            gcbf.parser,
            GcbfConfig,
            ["--agents", "6", "--envs", "2", "--explore-start", "0.5", "--lr-cbf", "1e-4", "--init-from", "x.pt"],
            dict(n_agents=6, n_envs=2, explore_start=0.5, lr_cbf=1e-4, init_from="x.pt"),
        ),
    ],
)
def test_the_baselines_command_lines_keep_their_flags_and_defaults(name, make_parser, cls, argv, expected):
    p = make_parser()
    over = {"out": "runs/x"} if name == "pic-residual" else None
    assert build_config(cls, p.parse_args([]), p, overrides=over) == cls(**(over or {}))
    cfg = build_config(cls, p.parse_args(argv), p, overrides=over)
    assert cfg == cls(**expected, **(over or {}))


def test_old_checkpoints_load_and_act(tmp_path):
    import maicbf_env
    from maicbf_env.learning.ma_icbf import MAICBFPolicy

    archived = sorted((ROOT / "benchmarks" / "results" / "archive").rglob("*.pt"))
    paths = sorted((ROOT / "maicbf_env" / "checkpoints").glob("ma-icbf_*.pt")) + [
        p
        for p in archived
        if not p.name.startswith("pic_")  # the archived PIC one: tests/test_pic.py
    ]
    assert len(paths) >= 6
    for p in paths:
        env = maicbf_env.parallel_env(n_agents=4, world="empty" if "empty" in p.name else "maze", max_steps=20)
        obs, _ = env.reset(seed=0)
        pol = MAICBFPolicy.from_checkpoint(p, env)
        u = pol.act(np.stack([obs[a] for a in env.possible_agents]))
        assert u.shape == (4, env.unwrapped.swarm.n_input) and np.isfinite(u).all()
        out = pol.save(tmp_path / p.name)  # re-saved in the nested format, it loads the same
        again = MAICBFPolicy.from_checkpoint(out, env)
        assert again.cfg == pol.cfg
        np.testing.assert_array_equal(again.act(np.stack([obs[a] for a in env.possible_agents])), u)


# ---------------------------------------------------------------------- the helper on its own
@dataclass
class _Inner:
    cli_prefix = "in"
    rate: float = option(0.5, help="a rate")
    tags: tuple[int, ...] = option((1, 2), help="some integers")

    def __post_init__(self):
        positive(self, "rate")


@dataclass
class _Outer:
    name: str = option("a", choices=("a", "b"), help="a choice")
    flag: bool = option(False, help="a switch")
    size: int | None = option(None, help="optional", aliases=("--sz",))
    mode: bool = option(True, flag="--mode", values={"off": False, "on": True}, help="a word for a bool")
    inner: _Inner = group(_Inner, "the inner group")

    def __post_init__(self):
        require(self.name in ("a", "b"), f"name must be a or b, got {self.name!r}")


def test_the_helper_on_a_small_config():
    p = argparse.ArgumentParser()
    add_config_arguments(p, _Outer, defaults={"inner.rate": 2.0})
    cfg = build_config(_Outer, p.parse_args(["--flag", "--sz", "3", "--in-tags", "4", "5", "--mode", "off"]), p)
    assert cfg == _Outer(flag=True, size=3, mode=False, inner=_Inner(rate=2.0, tags=(4, 5)))
    assert to_dict(cfg) == {"name": "a", "flag": True, "size": 3, "mode": False, "inner": {"rate": 2.0, "tags": [4, 5]}}
    assert from_dict(_Outer, to_dict(cfg)) == cfg
    with pytest.raises(ValueError, match=r"_Inner.rate \(--in-rate\) must be > 0"):
        build_config(_Outer, p.parse_args(["--in-rate", "-1"]))
    with pytest.raises(ValueError, match="--mode must be one of off, on"):
        build_config(_Outer, p.parse_args(["--mode", "maybe"]))
    with pytest.raises(KeyError, match="not there"):
        add_config_arguments(argparse.ArgumentParser(), _Outer, defaults={"inner.speed": 1})
    q = argparse.ArgumentParser()
    add_config_arguments(q, _Outer, exclude=("inner",))
    assert "--in-rate" not in q.format_help() and build_config(_Outer, q.parse_args([])) == _Outer()
