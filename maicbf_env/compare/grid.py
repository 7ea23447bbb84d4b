"""The grid of the comparison: method labels -> ``MethodSpec``, one episode -> ``Cell``, the product
of methods x worlds x agent counts x seeds x filter on/off -> ``Grid``."""

from __future__ import annotations

import json
import math
import re
from dataclasses import asdict, dataclass, field
from typing import Any


# --------------------------------------------------------------------------- methods
LEARNED = ("ma-icbf", "macbf", "gcbf", "informarl", "mappo", "pic")  # load_policy(env, world=...) factories


@dataclass(frozen=True)
class MethodSpec:
    """How a method label becomes a policy and a filter mode.

    policy: a registered name or a ``package.module:factory`` path (resolved in the worker).
    filter_mode: the safety filter mode used in the method's ``filter=on`` cells.
    kwargs: passed to the policy factory (``ma-icbf[m=4]`` -> ``m=4``).
    off_duplicate_of: the method whose ``filter=off`` cells are this method's (they are skipped).
    """

    label: str
    policy: str
    filter_mode: str = "mpc-icbf"
    kwargs: dict = field(default_factory=dict)
    learned: bool = False
    off_duplicate_of: str | None = None


METHODS: dict[str, MethodSpec] = {
    "ma-icbf": MethodSpec("ma-icbf", "ma-icbf", learned=True),
    # the same learned controller under the baseline filter (an exact QP with all N-1 constraints);
    # unfiltered it IS ma-icbf, so its filter-off cells are ma-icbf's and are not run twice
    "nn+mpc": MethodSpec("nn+mpc", "ma-icbf", filter_mode="nn+mpc", learned=True, off_duplicate_of="ma-icbf"),
    "macbf": MethodSpec("macbf", "macbf", learned=True),
    "gcbf": MethodSpec("gcbf", "gcbf", learned=True),
    "informarl": MethodSpec("informarl", "informarl", learned=True),
    "mappo": MethodSpec("mappo", "mappo", learned=True),
    "pic": MethodSpec("pic", "pic", learned=True),
    "nominal": MethodSpec("nominal", "nominal"),
}
DEFAULT_METHODS = ("ma-icbf", "nn+mpc", "macbf", "gcbf", "informarl", "mappo", "pic", "nominal")
# --protocol paper adds the paper's own pipeline (its "off" cells are ma-icbf's, not run twice)
PROTOCOL_METHODS = (*DEFAULT_METHODS[:2], "ma-icbf[safety=paper]", *DEFAULT_METHODS[2:])
DEFAULT_WORLDS = ("empty", "maze", "paper_maze")
DEFAULT_AGENTS = (4, 8, 16, 32, 64, 128, 256, 512, 1024)
# the sound filter's modes, then the paper's own pipeline without and with the sound filter behind it
# (learning.paper_pipeline; its trigger count is the row's filter_paper_triggers)
FILTER_MODES = ("mpc-icbf", "nn+mpc", "paper", "paper+backstop")
# the generalization table's cells: ma-icbf[m=M] under the filter, and under the paper's pipeline
GENERALIZATION_MODES = ("mpc-icbf", "paper+backstop")
# the learned methods ship checkpoints per world ('empty', 'maze'); the paper's maze uses the maze one
CHECKPOINT_WORLD = {"empty": "empty", "maze": "maze", "paper_maze": "maze"}

_LABEL_RE = re.compile(r"^(?P<name>[^\[\]]+?)(?:\[(?P<kw>[^\[\]]*)\])?$")


def _parse_value(text: str):
    """A bracket option's value: JSON (numbers, true/false, quoted strings) or a bare string."""
    try:
        return json.loads(text)
    except ValueError:
        return text


_IMPORT_PATH_RE = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$")


def _import_path_of(name: str) -> str:
    """The registered factory of ``name`` as an import path (worker processes import it)."""
    from .. import policies

    factory = policies._REGISTRY[name]
    if isinstance(factory, str):
        return factory
    module, qual = getattr(factory, "__module__", None), getattr(factory, "__qualname__", "")
    if module and module != "__main__" and "<" not in qual:
        return f"{module}:{qual}"
    return name  # defined in a script or a closure: only the in-process backend (1 worker) sees it


def parse_method(label: str, registered: dict[str, str] | None = None) -> MethodSpec:
    """``name`` or ``name[key=value,...]``: a method of ``METHODS``, a policy registered by name (in
    ``maicbf_env.policies`` or ``registered``) or a ``package.module:factory`` import path.  The
    option ``safety=nn+mpc|mpc-icbf`` picks the filter mode of the method's filtered cells; the
    others go to the policy factory (``ma-icbf[m=4]`` loads the checkpoint trained with 4 agents)."""
    from ..policies import available

    if not isinstance(label, str) or not label.strip():
        raise ValueError("a method must be a non-empty name")
    m = _LABEL_RE.match(label.strip())
    if m is None:
        raise ValueError(f"cannot read method {label!r}: expected NAME or NAME[key=value,...]")
    name, kwtext = m.group("name").strip(), m.group("kw")
    kwargs: dict[str, Any] = {}
    if kwtext:
        for part in kwtext.split(","):
            key, eq, value = part.partition("=")
            if not eq or not key.strip():
                raise ValueError(f"method {label!r}: option {part!r} is not key=value")
            kwargs[key.strip()] = _parse_value(value.strip())
    mode = kwargs.pop("safety", None)
    if mode is not None and mode not in FILTER_MODES:
        raise ValueError(f"method {label!r}: safety must be one of {', '.join(FILTER_MODES)}, got {mode!r}")
    registered = registered or {}
    # a method that differs from another only in its filter mode is that method when unfiltered:
    # its filter-off cells are the other's (not run twice)
    rest = ",".join(f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in kwargs.items())

    def with_rest(base_name: str) -> str:
        return f"{base_name}[{rest}]" if rest else base_name

    dup = with_rest(name) if mode is not None and mode != METHODS.get(name, MethodSpec("", "")).filter_mode else None
    if name in METHODS:
        base = METHODS[name]
        if base.off_duplicate_of:
            dup = with_rest(base.off_duplicate_of)
        spec = MethodSpec(
            label.strip(), base.policy, mode or base.filter_mode, {**base.kwargs, **kwargs}, base.learned, dup
        )
    elif name in registered:
        spec = MethodSpec(label.strip(), registered[name], mode or "mpc-icbf", kwargs, off_duplicate_of=dup)
    elif name in available():
        # a worker process does not see this process's policies.register(): pass an import path
        spec = MethodSpec(label.strip(), _import_path_of(name), mode or "mpc-icbf", kwargs, off_duplicate_of=dup)
    elif _IMPORT_PATH_RE.match(name):
        spec = MethodSpec(label.strip(), name, mode or "mpc-icbf", kwargs, off_duplicate_of=dup)
    else:
        known = sorted(set(METHODS) | set(available()) | set(registered))
        raise ValueError(
            f"unknown method {name!r}; known: {', '.join(known)} "
            f"(or a 'package.module:factory' import path, or register one with --register NAME=PATH)"
        )
    return spec


# --------------------------------------------------------------------------- the grid
@dataclass(frozen=True)
class Cell:
    """One episode of the sweep."""

    method: str  # the method label (``ma-icbf``, ``ma-icbf[m=4]``, ``mypkg.mod:factory``)
    world: str
    n_agents: int
    seed: int
    filter: str  # "on" | "off"
    steps: int | None  # episode length (None: the env's default max_steps)
    policy: str = ""  # resolved policy name / import path (filled by Grid)
    filter_mode: str = "mpc-icbf"
    policy_kwargs: tuple = ()  # sorted (key, value) pairs
    learned: bool = False
    until_arrived: bool = False  # the episode ends once every agent has arrived (the paper's protocol)

    @property
    def key(self) -> str:
        steps = "default" if self.steps is None else str(self.steps)
        tail = "|until-arrived" if self.until_arrived else ""
        return f"{self.method}|{self.world}|{self.n_agents}|{self.seed}|{self.filter}|{steps}{tail}"

    @property
    def slug(self) -> str:
        """A file-name-safe form of the key."""
        return re.sub(r"[^A-Za-z0-9_.=+-]+", "_", self.key.replace("|", "__"))

    @property
    def cost(self) -> float:
        """Rough seconds on an idle core, for the progress bar's ETA: set-up, then per step a fixed
        part and a part per agent (about 6x more with the filter; measured on the 2-core machine)."""
        steps = self.steps if self.steps is not None else _default_steps(self.world, self.n_agents)
        on = self.filter == "on"
        return 1.0 + (1.5 if on else 0.0) + steps * (5e-4 + self.n_agents * (15e-6 if on else 2.5e-6))

    def as_dict(self) -> dict:
        d = asdict(self)
        d["policy_kwargs"] = [list(kv) for kv in self.policy_kwargs]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Cell":
        d = dict(d)
        d["policy_kwargs"] = tuple(tuple(kv) for kv in d.get("policy_kwargs", ()))
        return cls(**d)


def _default_steps(world: str, n: int) -> int:
    """The env's default episode length (4 x side / (v_max dt)) without building an env."""
    side = (20.0 if world == "paper_maze" else 10.0) * math.sqrt(max(1.0, n / 64.0))
    return int(math.ceil(4.0 * side / (0.2 * 0.05)))


@dataclass
class Grid:
    """methods x worlds x agents x seeds x filters; ``cells()`` in a cheap-first order."""

    methods: tuple = DEFAULT_METHODS
    worlds: tuple = DEFAULT_WORLDS
    agents: tuple = DEFAULT_AGENTS
    seeds: tuple = tuple(range(5))
    filters: tuple = ("on", "off")
    steps: int | None = None
    registered: dict = field(default_factory=dict)  # extra names -> import paths
    # the paper's generalization table: ma-icbf[m=M] (trained with M agents), maze, filter on, N >= 256,
    # under the filter and under the paper's pipeline (GENERALIZATION_MODES)
    generalization: tuple = ()
    notes: tuple = ()  # said in the summary (e.g. why the generalization table is absent)
    until_arrived: bool = False  # every cell ends once all its agents have arrived

    def specs(self) -> list[MethodSpec]:
        return [parse_method(m, self.registered) for m in self.methods]

    def skipped(self) -> list[str]:
        """Why some cells of the product are not run (said in the summary)."""
        out = []
        labels = set(self.methods)
        for s in self.specs():
            if s.off_duplicate_of and "off" in self.filters:
                out.append(
                    f"`{s.label}` with the filter off is the bare `{s.off_duplicate_of}` controller: its "
                    f"filter-off cells are `{s.off_duplicate_of}`'s"
                    + ("" if s.off_duplicate_of in labels else " (not in this grid)")
                    + " and are not run twice."
                )
        return out

    def cells(self) -> list[Cell]:
        out = []
        for spec in self.specs():
            kw = tuple(sorted(spec.kwargs.items()))
            for world in self.worlds:
                for n in self.agents:
                    for seed in self.seeds:
                        for f in self.filters:
                            if f == "off" and spec.off_duplicate_of:
                                continue
                            out.append(
                                Cell(
                                    spec.label,
                                    world,
                                    int(n),
                                    int(seed),
                                    f,
                                    self.steps,
                                    spec.policy,
                                    spec.filter_mode,
                                    kw,
                                    spec.learned,
                                    self.until_arrived,
                                )
                            )
        if self.generalization and "maze" in self.worlds and "on" in self.filters:
            for m in self.generalization:
                for mode in GENERALIZATION_MODES:
                    spec = parse_method(
                        f"ma-icbf[m={int(m)}]" if mode == "mpc-icbf" else f"ma-icbf[m={int(m)},safety={mode}]"
                    )
                    kw = tuple(sorted(spec.kwargs.items()))
                    for n in self.agents:
                        if n >= 256:
                            out.extend(
                                Cell(
                                    spec.label,
                                    "maze",
                                    int(n),
                                    int(seed),
                                    "on",
                                    self.steps,
                                    spec.policy,
                                    spec.filter_mode,
                                    kw,
                                    True,
                                    self.until_arrived,
                                )
                                for seed in self.seeds
                            )
        out = list({c.key: c for c in out}.values())  # a generalization cell may also be in --methods
        order = {m: i for i, m in enumerate(self.methods)}
        out.sort(key=lambda c: (c.n_agents, c.world, order.get(c.method, 0), c.filter, c.seed))
        return out
