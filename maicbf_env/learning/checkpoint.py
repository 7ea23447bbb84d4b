"""Weights-only checkpoints: tensors and plain config values, nothing that unpickles objects.

A checkpoint is one ``.pt`` file written by ``torch.save`` of a dict of tensors, strings, numbers,
lists and dicts, read back with ``torch.load(..., weights_only=True)``; a JSON copy of its config
lies beside it (``name.pt`` -> ``name.json``) for people and tools.  Writes are atomic (a temporary
file in the same folder, then ``os.replace``), so a crash or Ctrl-C mid-write leaves the previous
version intact.

    save_checkpoint(path, method="ma-icbf", config=cfg_dict, state={"controller": net.state_dict()},
                    extra={"step": 70000})
    ckpt = load_checkpoint(path, method="ma-icbf")        # CheckpointError naming file and mismatch
    load_state(net, ckpt["state"]["controller"], path, "controller")
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Any

import torch

from maicbf_env.io import atomic_write_bytes, atomic_write_text

__all__ = [
    "CheckpointError",
    "FORMAT",
    "atomic_write_bytes",
    "atomic_write_text",
    "save_checkpoint",
    "load_checkpoint",
    "load_state",
    "check_layout",
    "optimizer_state",
    "load_optimizer_state",
]

FORMAT = "maicbf_env-checkpoint-v1"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: corrupt, truncated, of another method or shape."""


def _plain(value: Any, where: str) -> Any:
    """Check that a config value is JSON-able plain data (what weights_only loading accepts)."""
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    if isinstance(value, (list, tuple)):
        return [_plain(v, where) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v, where) for k, v in value.items()}
    raise TypeError(f"checkpoint {where} holds a {type(value).__name__}; only plain values are stored")


def save_checkpoint(
    path: str | os.PathLike, *, method: str, config: dict, state: dict[str, dict], extra: dict | None = None
) -> Path:
    """Save ``state`` (name -> state_dict of tensors) with the method's ``config`` (plain values)."""
    payload = {
        "format": FORMAT,
        "method": method,
        "config": _plain(config, "config"),
        "extra": _plain(extra or {}, "extra"),
        "state": {k: {p: t.detach().cpu() for p, t in sd.items()} for k, sd in state.items()},
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    path = atomic_write_bytes(path, buf.getvalue())
    atomic_write_text(
        path.with_suffix(".json"),
        json.dumps({"method": method, "config": payload["config"], "extra": payload["extra"]}, indent=2),
    )
    return path


def load_checkpoint(path: str | os.PathLike, method: str | None = None) -> dict:
    """Read a checkpoint weights-only; ``CheckpointError`` naming the file for anything wrong."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated zip, garbage bytes, a pickle with objects: all unusable
        raise CheckpointError(
            f"checkpoint {path} is corrupt or not a weights-only checkpoint: "
            f"{type(err).__name__}: {str(err).splitlines()[0][:200]}"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} is not a {FORMAT} file")
    if method is not None and payload.get("method") != method:
        raise CheckpointError(f"checkpoint {path} holds method {payload.get('method')!r}, expected {method!r}")
    for key in ("config", "state"):
        if not isinstance(payload.get(key), dict):
            raise CheckpointError(f"checkpoint {path} has no {key!r} section")
    return payload


def load_state(module: torch.nn.Module, state: dict | None, path, name: str) -> None:
    """``module.load_state_dict`` with an error that names the file, the part and the mismatch."""
    if state is None:
        raise CheckpointError(f"checkpoint {path} has no weights for {name!r}")
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [
        f"{k}: checkpoint {tuple(state[k].shape)} vs network {tuple(own[k].shape)}"
        for k in own
        if k in state and tuple(state[k].shape) != tuple(own[k].shape)
    ]
    if missing or unexpected or shapes:
        raise CheckpointError(
            f"checkpoint {path} does not fit the {name!r} network: "
            + "; ".join(
                filter(
                    None,
                    [
                        f"missing {missing[:4]}" if missing else "",
                        f"unexpected {unexpected[:4]}" if unexpected else "",
                        *shapes[:4],
                    ],
                )
            )
        )
    module.load_state_dict(state)


def check_layout(path, stored: dict, layout) -> None:
    """The env's observation layout must be the one the checkpoint was trained on."""
    if stored != layout.as_dict():
        raise CheckpointError(
            f"checkpoint {path} was trained on observation layout {stored}, the env has {layout.as_dict()}"
        )


def optimizer_state(opt: torch.optim.Optimizer) -> dict[str, torch.Tensor]:
    """An optimizer's per-parameter state as a flat {"<param index>.<name>": tensor} dict: what a
    weights-only checkpoint can hold (tensors, not objects)."""
    out: dict[str, torch.Tensor] = {}
    for pid, st in opt.state_dict()["state"].items():
        for k, v in st.items():
            out[f"{pid}.{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
    return out


def load_optimizer_state(opt: torch.optim.Optimizer, flat: dict[str, torch.Tensor]) -> None:
    """Inverse of ``optimizer_state`` (hyper-parameters stay those of ``opt``)."""
    sd = opt.state_dict()
    state: dict[int, dict] = {}
    for key, v in flat.items():
        pid, _, k = key.partition(".")
        state.setdefault(int(pid), {})[k] = v
    sd["state"] = state
    opt.load_state_dict(sd)
