"""MA-ICBF's training options: ``MAICBFConfig`` and its groups, each checked on construction.

    cfg = MAICBFConfig(agents=16, objective="es", es=ESConfig(pairs=8, sigma=0.02),
                       convention=ConventionConfig(kind="spread"))
    cfg.es.sigma, cfg.filtered_progress.horizon, cfg.loss.w_goal, cfg.convention.kind

The same fields are the command line of ``maicbf train ma-icbf`` (``maicbf_env/config_cli.py``: a
group's flags carry its prefix, ``--es-sigma``, ``--fp-horizon``, ``--convention-harmonics``; the loss's
have none, ``--w-goal``), and a bad value is refused with the same message from Python and from the
command line.  Checkpoints store ``to_dict(cfg)``; ``MAICBFConfig.from_dict`` also reads the flat dicts
of older checkpoints (``fp_horizon``, ``es_sigma``, ``convention``, ``convention_bounds``, ...).
"""

from __future__ import annotations

from dataclasses import dataclass

from maicbf_env.config_cli import (
    from_dict,
    group,
    in_range,
    non_negative,
    one_of,
    option,
    positive,
    positive_int,
    require,
    to_dict,
)

from .convention import air_limits, band_limits
from .losses import ICBFLossConfig

__all__ = [
    "MAICBFConfig",
    "FilteredProgressConfig",
    "ESConfig",
    "ConventionConfig",
    "CONVENTIONS",
    "OBJECTIVES",
    "convention_limits",
]

WORLDS = ("empty", "maze", "paper_maze")
DYNAMICS = ("quadrotor", "double_integrator")
COLLECT_SAFETY = ("mpc-icbf", "nn+mpc")
OBJECTIVES = ("icbf", "filtered-progress", "es")
ES_PARAMS = ("last", "head", "all", "convention", "convention+last")
ES_PROGRESS = ("route", "horizontal")
# the fitted altitude conventions (convention.py): "altitude" aims at a cruise altitude by heading in
# the free air above the band of starts and goals; "spread" aims, over the whole air, at a mix of the
# heading's layer and the agent's own place in the band of goals, the mix fitted too (every agent of
# a flow keeps its own altitude)
CONVENTIONS = ("altitude", "spread")


def convention_limits(kind: str, z_band, arena_height: float, agent_radius: float) -> tuple[float, float]:
    """The (lo, hi) cruise altitudes of convention ``kind`` in an env with these settings."""
    if kind not in CONVENTIONS:
        raise ValueError(f"convention must be one of {CONVENTIONS}, got {kind!r}")
    if kind == "altitude":
        return band_limits(z_band, arena_height, agent_radius)
    return air_limits(arena_height, agent_radius)


def _pair(cfg, name: str, ordered: bool = True) -> None:
    v = getattr(cfg, name)
    if v is None:
        return
    from maicbf_env.config_cli import describe

    ok = (
        isinstance(v, tuple) and len(v) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
    )
    if not ok or (ordered and not v[0] <= v[1]):
        raise ValueError(f"{describe(cfg, name)} must be two numbers LO <= HI, got {v!r}")


@dataclass
class FilteredProgressConfig:
    """``objective="filtered-progress"``: advantage-weighted regression on the progress bought through
    the filter (ma_icbf_progress.py)."""

    cli_prefix = "fp"
    horizon: int = option(
        60,
        help="return horizon: steps over which an agent-step's return (progress - "
        "corr_penalty * corrections) is summed",
    )
    lat: float = option(0.3, help="lateral exploration: aims up to this far to either side of the waypoint (m)")
    # centred on 1 (an off-centre range biases the weighted regression towards its mean where the
    # advantage signal is weak: a first run with 0.7-1.2 learned to fly slower), and within the
    # envelope (k(x) cruises at 0.9 of it)
    speed: tuple[float, float] = option(
        (0.85, 1.15), metavar=("LO", "HI"), help="exploration cruise-speed range, fraction of k(x)'s"
    )
    corr_penalty: float = option(0.02, help="metres of progress one unit of filter correction costs")
    beta: float = option(1.0, help="AWR temperature, in standard deviations of the advantage")
    fit_steps: int = option(400, help="Adam steps per round (value net, then controller)")
    paired: bool = option(
        False, help="advantages from mirrored branches of the same swarm (common random numbers) instead of a value net"
    )
    probe_frac: float = option(0.15, help="--fp-paired: fraction of the agents exploring in each branch pair")

    def __post_init__(self):
        positive_int(self, "horizon", "fit_steps")
        non_negative(self, "lat", "corr_penalty")
        positive(self, "beta")
        in_range(self, "probe_frac", 0.0, 1.0, lo_open=True)
        _pair(self, "speed")
        require(min(self.speed) > 0, f"FilteredProgressConfig.speed (--fp-speed) must be positive, got {self.speed!r}")


@dataclass
class ESConfig:
    """``objective="es"``: evolution strategies on the swarm's progress through the filter
    (ma_icbf_es.py)."""

    cli_prefix = "es"
    params: str = option(
        "last",
        choices=ES_PARAMS,
        help="the parameters perturbed: the controller's output layer, head MLP, all; the learned "
        "convention's, alone or with the output layer",
    )
    pairs: int = option(8, help="antithetic pairs per generation")
    sigma: float = option(0.02, help="perturbation scale (parameter units)")
    lr: float = option(0.01, help="Adam step size on the parameters")
    horizon: int = option(400, help="steps of each candidate episode")
    seeds: int = option(2, help="episodes (env seeds, shared by all candidates of a generation) per candidate")
    w_trigger: float = option(
        0.5, help="fitness cost of the filter's trigger rate, in units of progress (fraction of v_max)"
    )
    w_modified: float = option(
        0.0, help="fitness cost of the fraction of agent-steps whose proposal the filter changed"
    )
    reference: str | None = option(
        None,
        choices=("nominal",),
        help="nominal: charge only the trigger / modified rates above k(x)'s on the same starts",
    )
    weight_decay: float = option(0.0, help="pull of theta towards 0 (delta = 0 is k(x) when the last layer is ES's)")
    progress: str = option(
        "route",
        choices=ES_PROGRESS,
        help="the progress scored: along the route in 3-D (the reach metric's distance), or its "
        "horizontal part (a climb beside the horizontal travel is not lost progress)",
    )
    w_correction: float = option(0.0, help="fitness cost of the filter's mean correction per agent-step")

    def __post_init__(self):
        one_of(self, "params", ES_PARAMS)
        positive_int(self, "pairs", "horizon", "seeds")
        positive(self, "sigma", "lr")
        non_negative(self, "w_trigger", "w_modified", "weight_decay", "w_correction")
        one_of(self, "reference", ("nominal",), allow_none=True)
        one_of(self, "progress", ES_PROGRESS)


@dataclass
class ConventionConfig:
    """A fitted altitude convention (convention.py): k(x) aims at a cruise altitude that is a fitted
    function of heading while in transit; ``kind=None`` = the plain waypoint."""

    cli_prefix = "convention"
    kind: str | None = option(
        None,
        flag="--convention",
        choices=CONVENTIONS,
        help="a learned altitude convention: while in transit k(x) aims at a cruise altitude "
        "learned as a function of heading above the band of goals (altitude), or over "
        "the whole air mixed with the agent's own place in the band of goals, the mix "
        "fitted too (spread) (needs --objective es)",
    )
    harmonics: int = option(4, help="Fourier harmonics of the heading")
    until: float = option(2.0, help="cruise while the goal is at least this far away horizontally (metres)")
    init_std: float = option(0.01, help="std of the random start of its coefficients (0: one cruise altitude)")
    goal_heading: bool = option(
        False, help="a series on the goal's heading too (the maze's waypoint heading turns at corners)"
    )
    bounds: tuple[float, float] | None = option(
        None, metavar=("LO", "HI"), help="cruise altitudes (m); unset: from the training env"
    )
    band: tuple[float, float] | None = option(
        None, metavar=("LO", "HI"), help="spread: the band of goal altitudes (m); unset: the training env's z_band"
    )

    def __post_init__(self):
        one_of(self, "kind", CONVENTIONS, allow_none=True)
        positive_int(self, "harmonics")
        positive(self, "until")
        non_negative(self, "init_std")
        _pair(self, "bounds")
        _pair(self, "band")


def _hidden(cfg, name: str) -> None:
    from maicbf_env.config_cli import describe

    v = getattr(cfg, name)
    if not (isinstance(v, tuple) and v and all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in v)):
        raise ValueError(f"{describe(cfg, name)} must be one or more positive integers (layer widths), got {v!r}")


@dataclass
class MAICBFConfig:
    """Every option of a training run (stored in the checkpoint)."""

    agents: int = option(16, help="agents in the training env")
    world: str = option("maze", choices=WORLDS, help="training world")
    dynamics: str = option("quadrotor", choices=DYNAMICS, help="agent model")
    steps: int = option(70_000, help="training env steps (paper: 70,000)")
    seed: int = option(0, help="seed of the starts, goals, exploration and initial weights")
    lr: float = option(1e-3, help="Adam step size (paper: 1e-3)")
    batch: int = option(128, help="samples per Adam update")
    buffer: int = option(20_000, help="agent samples kept: the most recent ~1,250 env steps at 16 agents")
    update_every: int = option(8, help="env steps between Adam updates")
    episode_steps: int = option(1500, help="training episode length (then a fresh start/goal draw)")
    explore_noise: float = option(0.1, help="Gaussian exploration, fraction of the input limits")
    eval_every: int = option(5000, help="env steps between evaluations")
    eval_steps: int = option(1500, help="evaluation episode length (steps of 0.05 s)")
    eval_seeds: int = option(2, help="evaluation episodes")
    grad_clip: float = option(10.0, help="gradient-norm clip of each update")
    point_hidden: tuple[int, ...] = option((32, 64), help="widths of the PointNet encoders' per-point layers")
    hidden: tuple[int, ...] = option((64, 64), help="widths of the head MLPs")
    activation: str = option(
        "relu",
        choices=("relu", "tanh"),
        help="the controller head's hidden activation (tanh cannot die; see nets.ControllerNet)",
    )
    pos_scale: float = option(1.0, help="position scale of the networks' inputs (metres)")
    area_size: float | None = option(
        None, help="training world side in metres (unset: the env's default, 10 m up to 64 agents)"
    )
    # filter in the loop: collect with the learned controller + ICBFSafetyWrapper in this mode (the
    # applied = filtered action goes to the env and the buffer; the loss's filter term imitates it)
    collect_safety: str | None = option(
        None,
        choices=COLLECT_SAFETY,
        help="collect with the learned controller + ICBFSafetyWrapper in this mode (filter in the loop)",
    )
    zero_init: bool = option(False, help="start the controller at delta = 0 (u = k(x)): its last layer zeroed")
    init_certificate: str | None = option(None, help="start the certificate from this ma-icbf checkpoint")
    init_from: str | None = option(
        None, help="start both networks from this ma-icbf checkpoint (continue a shipped controller)"
    )
    loss: ICBFLossConfig = group(ICBFLossConfig, "the loss of eq. loss_h and this project's terms (objective icbf)")
    # "icbf": the loss of eq. loss_h (+ the goal / filter / progress terms); "filtered-progress":
    # advantage-weighted regression on the progress bought through the filter (ma_icbf_progress.py);
    # "es": evolution strategies on the swarm's progress through the filter (ma_icbf_es.py)
    objective: str = option(
        "icbf",
        choices=OBJECTIVES,
        help="icbf: the paper's loss (+ the loss options); filtered-progress: advantage-weighted "
        "regression on the route progress bought through the safety filter; es: evolution "
        "strategies on the whole swarm's progress through the filter",
    )
    filtered_progress: FilteredProgressConfig = group(FilteredProgressConfig, "objective filtered-progress")
    es: ESConfig = group(ESConfig, "objective es")
    convention: ConventionConfig = group(ConventionConfig, "a learned altitude convention (objective es)")

    def __post_init__(self):
        positive_int(
            self,
            "agents",
            "steps",
            "batch",
            "buffer",
            "update_every",
            "episode_steps",
            "eval_every",
            "eval_steps",
            "eval_seeds",
        )
        require(
            isinstance(self.seed, int) and not isinstance(self.seed, bool),
            f"MAICBFConfig.seed (--seed) must be an integer, got {self.seed!r}",
        )
        one_of(self, "world", WORLDS)
        one_of(self, "dynamics", DYNAMICS)
        positive(self, "lr", "grad_clip", "pos_scale")
        non_negative(self, "explore_noise")
        if self.area_size is not None:
            positive(self, "area_size")
        _hidden(self, "point_hidden")
        _hidden(self, "hidden")
        one_of(self, "activation", ("relu", "tanh"))
        one_of(self, "collect_safety", COLLECT_SAFETY, allow_none=True)
        one_of(self, "objective", OBJECTIVES)
        for name, cls in (
            ("loss", ICBFLossConfig),
            ("filtered_progress", FilteredProgressConfig),
            ("es", ESConfig),
            ("convention", ConventionConfig),
        ):
            require(
                isinstance(getattr(self, name), cls),
                f"MAICBFConfig.{name} must be a {cls.__name__}, got {type(getattr(self, name)).__name__}",
            )
        kind = self.convention.kind
        require(
            kind is None or self.objective == "es",
            "a learned convention (--convention) is trained by --objective es only: its rule is shared by every "
            "agent, so its credit is the whole swarm's",
        )
        require(
            not self.es.params.startswith("convention") or kind is not None,
            f"--es-params {self.es.params} needs --convention altitude or spread",
        )
        require(
            kind is None or self.dynamics == "quadrotor", f"--convention {kind} needs quadrotor dynamics (3-D agents)"
        )
        require(
            self.objective != "filtered-progress" or self.filtered_progress.horizon < self.episode_steps,
            f"--fp-horizon ({self.filtered_progress.horizon}) must be shorter than --episode-steps "
            f"({self.episode_steps})",
        )
        require(
            self.loss.w_filter == 0 or self.collect_safety is not None,
            "--w-filter > 0 needs --collect-safety (the filter's actions are its target)",
        )
        require(
            self.loss.w_goal_free == 0 or self.collect_safety is not None,
            "--w-goal-free > 0 needs --collect-safety (it weights the samples the filter let pass)",
        )
        require(
            not (self.zero_init and self.init_from) or self.objective == "es",
            "--zero-init and --init-from exclude each other (except with --objective es: load, then zero the "
            "controller's last layer)",
        )

    def as_dict(self) -> dict:
        return to_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "MAICBFConfig":
        """A stored config: this format (nested groups) or the flat one of older checkpoints."""
        d = dict(d)
        if "fp_speed_lo" in d or "fp_speed_hi" in d:
            default = FilteredProgressConfig().speed
            d["fp_speed"] = [d.pop("fp_speed_lo", default[0]), d.pop("fp_speed_hi", default[1])]
        return from_dict(cls, d, legacy=LEGACY_KEYS)


# the flat keys of older checkpoints -> their place in the groups
LEGACY_KEYS = {
    **{
        f"fp_{k}": f"filtered_progress.{k}"
        for k in ("horizon", "lat", "speed", "corr_penalty", "beta", "fit_steps", "paired", "probe_frac")
    },
    **{
        f"es_{k}": f"es.{k}"
        for k in (
            "params",
            "pairs",
            "sigma",
            "lr",
            "horizon",
            "seeds",
            "w_trigger",
            "w_modified",
            "reference",
            "weight_decay",
            "progress",
            "w_correction",
        )
    },
    "convention": "convention.kind",
    **{
        f"convention_{k}": f"convention.{k}"
        for k in ("harmonics", "until", "init_std", "goal_heading", "bounds", "band")
    },
}
