"""One policy protocol for every method of the project and for users' own, adapters, and a registry.

A ``BatchPolicy`` acts on the batch of all agents at once::

    policy.reset(n_agents, seed)              # at episode start (seeds its randomness, sizes its state)
    actions = policy.act(obs)                 # (N, obs_dim) float32 -> (N, m) physical units
    policy.name                               # a short label for tables

Learned policies add ``save(path)``.  The observation slices are read through
``maicbf_env.obs.ObsLayout`` (``env.unwrapped.layout``), never by hand.

Adapters make a policy out of what users already have::

    as_policy(lambda obs: ..., env)                   # a callable on (N, obs_dim) arrays or on dicts
    as_policy(sb3_model)                              # anything with predict(obs, deterministic=True)
    as_policy(torch_module)                           # a torch.nn.Module mapping (N, obs_dim) -> (N, m)

The registry builds the project's methods by name: ``make("nominal", env)``, ``make("greedy", env,
scale=2.0)``, and the learned ones from their shipped checkpoints (``load("ma-icbf", m=16)``); a
``"package.module:attr"`` import path works wherever a name does.  Factories are stored as import
paths, so nothing heavy (torch) is imported until a method is asked for.
"""

from __future__ import annotations

import importlib
import sys
from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "BatchPolicy",
    "PolicyBase",
    "EnvPolicy",
    "CallablePolicy",
    "SB3Policy",
    "TorchModulePolicy",
    "as_policy",
    "register",
    "make",
    "load",
    "available",
]


@runtime_checkable
class BatchPolicy(Protocol):
    """What ``rollout`` and the comparison need from a method."""

    name: str

    def reset(self, n_agents: int, seed: int | None = None) -> None: ...

    def act(self, obs: np.ndarray) -> np.ndarray: ...


class PolicyBase:
    """Convenience base: a name, a no-op ``reset``, and ``__call__`` on arrays or PettingZoo dicts."""

    name = "policy"

    def reset(self, n_agents: int, seed: int | None = None) -> None:
        """Stateless by default."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def act_dict(self, obs: dict) -> dict:
        """PettingZoo dicts: {agent: obs} -> {agent: action}, in the dict's order."""
        names = list(obs)
        out = self.act(np.stack([np.asarray(obs[a]) for a in names]))
        return dict(zip(names, out))

    def __call__(self, obs):
        return self.act_dict(obs) if isinstance(obs, dict) else self.act(np.asarray(obs))


class EnvPolicy(PolicyBase):
    """A policy that needs the env's dynamics model (for k(x)) and observation layout."""

    def __init__(self, env):
        swarm = getattr(env.unwrapped, "swarm", None)
        if swarm is None:
            raise TypeError(f"{type(self).__name__} needs a maicbf_env environment, got {type(env).__name__}")
        self.model = swarm.model
        self.layout = swarm.layout


class CallablePolicy(PolicyBase):
    """Any callable on (N, obs_dim) arrays, or on PettingZoo dicts {agent: obs} -> {agent: action}.

    ``takes="auto"`` calls it with the array first; if that raises (or returns a dict) it is treated
    as a dict policy from then on.  ``agents`` names the rows for dict policies (default
    ``agent_0 .. agent_{N-1}``, the env's names).
    """

    def __init__(self, fn: Callable, takes: str = "auto", agents: list[str] | None = None, name: str | None = None):
        if not callable(fn):
            raise TypeError(f"policy must be callable, got {type(fn).__name__}")
        if takes not in ("auto", "array", "dict"):
            raise ValueError(f"takes must be 'auto', 'array' or 'dict', got {takes!r}")
        self.fn, self.takes, self.agents = fn, takes, agents
        self.name = name or getattr(fn, "__name__", type(fn).__name__)

    def _names(self, n: int) -> list[str]:
        if self.agents is not None:
            if len(self.agents) != n:
                raise ValueError(f"policy was given {len(self.agents)} agent names for {n} observations")
            return list(self.agents)
        return [f"agent_{i}" for i in range(n)]

    def _call_dict(self, obs: np.ndarray) -> np.ndarray:
        names = self._names(len(obs))
        out = self.fn(dict(zip(names, obs)))
        if not isinstance(out, dict):
            raise TypeError(f"dict policy {self.name!r} must return a dict of actions, got {type(out).__name__}")
        missing = [a for a in names if a not in out]
        if missing:
            raise ValueError(f"dict policy {self.name!r} returned no action for {missing[:5]}")
        return np.stack([np.asarray(out[a], dtype=float) for a in names])

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self.takes == "dict":
            return self._call_dict(obs)
        if self.takes == "array":
            return np.asarray(self.fn(obs), dtype=float)
        try:
            out = self.fn(obs)
        except (TypeError, KeyError, IndexError, ValueError, AttributeError):
            out = None
        if out is None or isinstance(out, dict):
            self.takes = "dict"
            return self._call_dict(obs)
        self.takes = "array"
        return np.asarray(out, dtype=float)


class SB3Policy(PolicyBase):
    """A stable-baselines3 model (or anything with ``predict(obs, deterministic=...)``)."""

    def __init__(self, model, deterministic: bool = True, name: str = "sb3"):
        self.model, self.deterministic, self.name = model, deterministic, name

    def act(self, obs: np.ndarray) -> np.ndarray:
        action, _ = self.model.predict(obs, deterministic=self.deterministic)
        return np.asarray(action, dtype=float)


class TorchModulePolicy(PolicyBase):
    """A torch module mapping an (N, obs_dim) float32 tensor to (N, m) actions (run without grad)."""

    def __init__(self, module, name: str | None = None):
        self.module = module
        self.name = name or type(module).__name__

    def act(self, obs: np.ndarray) -> np.ndarray:
        import torch

        param = next(self.module.parameters(), None)
        device = param.device if param is not None else "cpu"
        with torch.no_grad():
            out = self.module(torch.as_tensor(np.asarray(obs, dtype=np.float32), device=device))
        return out.detach().cpu().double().numpy()


def _is_torch_module(obj) -> bool:
    torch = sys.modules.get("torch")  # a module instance means torch is already imported
    return torch is not None and isinstance(obj, torch.nn.Module)


def as_policy(obj: Any, env=None, name: str | None = None) -> BatchPolicy:
    """A ``BatchPolicy`` from a policy, a registered name, an SB3 model, a torch module or a callable."""
    if isinstance(obj, str):
        return make(obj, env)
    if isinstance(obj, BatchPolicy):
        if env is not None and callable(getattr(obj, "bind", None)):
            obj.bind(env)  # a policy that reads per-agent task data (its own goal) from the env it acts in
        return obj
    if hasattr(obj, "predict") and not _is_torch_module(obj):
        return SB3Policy(obj, name=name or "sb3")
    if _is_torch_module(obj):
        return TorchModulePolicy(obj, name=name)
    if callable(obj):
        agents = list(env.unwrapped.possible_agents) if env is not None else None
        return CallablePolicy(obj, agents=agents, name=name)
    raise TypeError(
        f"cannot make a policy out of {type(obj).__name__}: pass a BatchPolicy, a registered name "
        f"({', '.join(available())}), an SB3 model, a torch module or a callable"
    )


# --------------------------------------------------------------------------- registry
# name -> factory(env, **kwargs) or "module:attr" of one (imported on first use)
_REGISTRY: dict[str, str | Callable[..., BatchPolicy]] = {
    "nominal": "maicbf_env.controllers:NominalPolicy",
    "greedy": "maicbf_env.baselines.simple_policies:GoalGreedyPolicy",
    "random": "maicbf_env.baselines.simple_policies:RandomPolicy",
    "max-input": "maicbf_env.baselines.simple_policies:MaxInputPolicy",
    "chaser": "maicbf_env.baselines.simple_policies:ChaserPolicy",
    # learned methods: factory(env=None, **kwargs) loads the shipped checkpoint (torch needed)
    "ma-icbf": "maicbf_env.learning.ma_icbf:load_policy",
    "mappo": "maicbf_env.baselines.mappo:load_policy",
    "pic": "maicbf_env.baselines.pic:load_policy",
    "informarl": "maicbf_env.baselines.informarl:load_policy",
    # this project's variants of the two: the Gaussian mean is k(x) + the network (not the published methods)
    "mappo-residual": "maicbf_env.baselines.mappo:load_residual_policy",
    "informarl-residual": "maicbf_env.baselines.informarl:load_residual_policy",
    # this project's PIC variant: the actor's velocity reference on top of k(x)'s (not PIC as published)
    "pic-residual": "maicbf_env.baselines.pic_residual:load_policy",
    "macbf": "maicbf_env.baselines.macbf:load_policy",
    "gcbf": "maicbf_env.baselines.gcbf:load_policy",
}


def register(name: str, factory: str | Callable[..., BatchPolicy], overwrite: bool = False) -> None:
    """Add a method: ``factory(env, **kwargs) -> BatchPolicy`` or its ``"module:attr"`` path."""
    if not isinstance(name, str) or not name:
        raise ValueError("policy name must be a non-empty string")
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"policy {name!r} is already registered (pass overwrite=True to replace it)")
    if not (callable(factory) or (isinstance(factory, str) and ":" in factory)):
        raise TypeError("factory must be callable or a 'module:attr' import path")
    _REGISTRY[name] = factory


def available() -> list[str]:
    return sorted(_REGISTRY)


def _resolve(path: str) -> Callable[..., BatchPolicy]:
    module, _, attr = path.partition(":")
    try:
        obj = importlib.import_module(module)
        for part in attr.split("."):
            obj = getattr(obj, part)
    except ImportError as err:
        missing = _missing_learn_dependency(err)
        if missing is not None:
            raise ImportError(
                f"policy factory {path!r} needs {missing}, which is not installed: the learned "
                f"methods need the [learn] extra: pip install 'maicbf_env[learn]' (for a CPU-only "
                f"torch, first: pip install torch --index-url https://download.pytorch.org/whl/cpu)"
            ) from None
        raise ValueError(f"cannot import policy factory {path!r}: {err}") from None
    except AttributeError as err:
        raise ValueError(f"cannot import policy factory {path!r}: {err}") from None
    return obj


# what the [learn] extra installs (pyproject.toml), by top-level module name
_LEARN_MODULES = ("torch", "stable_baselines3", "supersuit")


def _missing_learn_dependency(err: ImportError) -> str | None:
    """The [learn] extra's module an ImportError is about (``torch``...), or None."""
    name = (getattr(err, "name", None) or "").split(".")[0]
    return name if name in _LEARN_MODULES else None


def _split_options(name):
    """``"name[key=value,...]"`` -> ("name", {key: value}) (values read as JSON, else strings), the
    comparison's method syntax; a plain name -> (name, {})."""
    import json
    import re

    if not isinstance(name, str):
        return name, {}
    m = re.match(r"^(?P<name>[^\[\]]+?)\[(?P<kw>[^\[\]]*)\]$", name.strip())
    if m is None:
        return name, {}
    out = {}
    for part in filter(None, (p.strip() for p in m.group("kw").split(","))):
        key, eq, value = part.partition("=")
        if not eq or not key.strip():
            raise ValueError(f"policy {name!r}: option {part!r} is not key=value")
        try:
            out[key.strip()] = json.loads(value.strip())
        except ValueError:
            out[key.strip()] = value.strip()
    return m.group("name").strip(), out


def make(name: str, env=None, **kwargs) -> BatchPolicy:
    """Build a method by registered name (or ``"module:attr"`` path): ``factory(env, **kwargs)``.

    ``"name[key=value,...]"`` passes the options in brackets too (the comparison's syntax):
    ``make("nominal[rule=spread]", env)`` is k(x) with the hand spread rule.
    Simple policies need the env (its model and layout); learned ones load their shipped checkpoint
    and take the env only to check that it fits."""
    base_name, opts = _split_options(name)
    if opts or base_name != name:
        if base_name not in _REGISTRY:
            raise ValueError(f"unknown policy {base_name!r}; registered: {', '.join(available())}")
        clash = sorted(set(opts) & set(kwargs))
        if clash:
            raise ValueError(f"policy {name!r}: options {clash} given both in brackets and as keywords")
        name, kwargs = base_name, {**opts, **kwargs}
    if name in _REGISTRY:
        factory = _REGISTRY[name]
    elif isinstance(name, str) and ":" in name:
        factory = name
    else:
        raise ValueError(
            f"unknown policy {name!r}; registered: {', '.join(available())} "
            f"(or give a 'package.module:factory' import path)"
        )
    if isinstance(factory, str):
        factory = _resolve(factory)
    policy = factory(env, **kwargs)
    if not isinstance(policy, BatchPolicy):
        raise TypeError(
            f"factory for {name!r} returned {type(policy).__name__}, which is not a BatchPolicy "
            f"(needs name, reset(n_agents, seed), act(obs))"
        )
    return policy


load = make  # reads better for the learned methods: policies.load("ma-icbf", m=16)
