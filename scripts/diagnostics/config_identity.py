"""Fingerprints that a change to the trainers' option handling must leave unchanged: the weights
after tiny training runs through each trainer's command line, and the actions of every shipped and
archived MA-ICBF / PPO checkpoint and of every shipped PIC, pic-residual, MA-CBF and GCBF
checkpoint on a fixed observation batch.

    python scripts/diagnostics/config_identity.py --out /tmp/ids_before.json
    (change the code)
    python scripts/diagnostics/config_identity.py --out /tmp/ids_after.json --compare /tmp/ids_before.json

The runs: MA-ICBF's joint training (300 env steps, filter in the loop), its filtered-progress and
evolution-strategies objectives (with and without a learned convention), the vector trainer, and one
PPO iteration each of MAPPO and InforMARL, and a few hundred env steps each of PIC, pic-residual,
MA-CBF and GCBF.  Only the weights are hashed (the stored config, the
command and the timings may differ).  Single-threaded torch; a few minutes on one core.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]

TINY = ["--eval-steps", "10", "--eval-seeds", "1", "--quiet", "--threads", "1"]
SMALL_NETS = ["--hidden", "16", "--point-hidden", "8", "16"]
RUNS = {
    "ma-icbf icbf": [
        *"ma-icbf --agents 4 --world empty --area-size 3 --steps 300 --episode-steps 100 --eval-every 150 --batch 32 --update-every 2 --collect-safety mpc-icbf --w-filter 1 --w-goal-free 0.5 --w-progress 0.5".split(),
        *SMALL_NETS,
        *TINY,
    ],
    "ma-icbf filtered-progress": [
        *"ma-icbf --agents 8 --world maze --steps 60 --episode-steps 30 --eval-every 30 --objective filtered-progress --fp-horizon 10 --fp-fit-steps 3 --fp-speed 0.9 1.1".split(),
        *SMALL_NETS,
        *TINY,
    ],
    "ma-icbf filtered-progress paired": [
        *"ma-icbf --agents 10 --world maze --steps 80 --episode-steps 40 --eval-every 80 --objective filtered-progress --fp-horizon 10 --fp-fit-steps 3 --fp-paired --fp-probe-frac 0.3 --seed 1".split(),
        *SMALL_NETS,
        *TINY,
    ],
    "ma-icbf es": [
        *"ma-icbf --agents 8 --world maze --steps 160 --eval-every 1000000 --objective es --es-pairs 2 --es-seeds 1 --es-horizon 20 --es-sigma 0.03 --es-w-trigger 1 --es-reference nominal".split(),
        *SMALL_NETS,
        *TINY,
    ],
    "ma-icbf es convention": [
        *"ma-icbf --agents 8 --world empty --steps 160 --eval-every 1000000 --objective es --es-params convention --es-pairs 2 --es-seeds 1 --es-horizon 20 --convention spread --es-progress horizontal".split(),
        *SMALL_NETS,
        *TINY,
    ],
    "mappo": [
        *"mappo --agents 4 --world empty --envs 2 --episode-steps 20 --steps 40 --hidden 16 --epochs 2 --minibatches 2".split(),
        *TINY,
    ],
    "informarl": [
        *"informarl --agents 4 --world maze --envs 2 --episode-steps 20 --steps 40 --hidden 16 --epochs 1 --action residual --reward env --cap-progress".split(),
        *TINY,
    ],
    "pic": [
        *"pic --agents 4 --world empty --envs 2 --episode-steps 20 --steps 200 --hidden 16 --batch-size 32 --buffer-size 1000 --update-every 50 --actor-updates 2 --critic-updates 2 --eval-every 100 --eval-agents 4".split(),
        *TINY,
    ],
    "pic-residual": [
        *"pic-residual --agents 4 --world maze --n-envs 2 --max-steps 40 --steps 200 --batch-size 16 --buffer-size 1000 --update-every 50 --updates 2 --critic-updates 2 --action-repeat 2 --eval-every 100 --eval-seeds 1000 --collision-penalty 3 --cap-progress --quiet --threads 1".split()
    ],
    "macbf": [
        *"macbf --agents 4 --world empty --area-size 3 --episode-steps 30 --steps 60 --accum-steps 5 --log-every 20 --eval-every 60 --eval-agents 4 --eval-steps 10 --quiet --threads 1".split()
    ],
    "gcbf": [
        *"gcbf --agents 4 --world empty --area-size 3 --episode-steps 30 --steps 60 --update-every 20 --inner-iter 2 --batch-snapshots 8 --log-every 20 --eval-every 60 --eval-agents 4 --explore-start 0.5 --eval-steps 10 --quiet --threads 1".split()
    ],
}
FINAL = {"pic-residual": "pic-residual_maze.pt"}  # the final checkpoint's name where it is not final.pt
VECTOR = [
    "--agents",
    "4",
    "--envs",
    "2",
    "--world",
    "empty",
    "--steps",
    "40",
    "--batch",
    "16",
    "--eval-every",
    "20",
    "--episode-steps",
    "20",
    "--quiet",
]


def state_hash(path: Path) -> str:
    from maicbf_env.learning.checkpoint import load_checkpoint

    ck = load_checkpoint(path, method=json.loads(path.with_suffix(".json").read_text())["method"])
    h = hashlib.sha256()
    for net in sorted(ck["state"]):
        for k in sorted(ck["state"][net]):
            v = ck["state"][net][k]
            h.update(f"{net}.{k}".encode())
            h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def action_hash(pol, env) -> str:
    obs, _ = env.reset(seed=123)
    o = np.stack([obs[a] for a in env.possible_agents]).astype(np.float64)
    rng = np.random.default_rng(0)
    o2 = o + rng.normal(0.0, 0.05, o.shape) * (o != 0)  # a second, perturbed batch of the same layout
    acts = np.concatenate([np.asarray(pol.act(o), dtype=np.float64), np.asarray(pol.act(o2), dtype=np.float64)])
    return hashlib.sha256(acts.tobytes()).hexdigest()


def checkpoint_actions() -> dict:
    from maicbf_env.env import parallel_env

    out = {}
    paths = sorted((ROOT / "maicbf_env" / "checkpoints").glob("*.pt")) + sorted(
        (ROOT / "benchmarks" / "results" / "archive").rglob("*.pt")
    )
    for p in paths:
        meta = json.loads(p.with_suffix(".json").read_text()) if p.with_suffix(".json").is_file() else None
        method = meta["method"] if meta else "ma-icbf"
        if method == "ma-icbf":
            from maicbf_env.learning.ma_icbf import MAICBFPolicy

            world = "empty" if "empty" in p.name else "maze"
            env = parallel_env(n_agents=16, world=world, max_steps=50)
            pol = MAICBFPolicy.from_checkpoint(p, env)
        elif method in ("mappo", "informarl"):
            import importlib

            mod = importlib.import_module(f"maicbf_env.baselines.{method}")
            env = parallel_env(n_agents=8, world="empty" if "empty" in p.name else "maze", max_steps=50)
            pol = mod.load(p, env)
        elif method in ("pic", "pic-residual", "macbf", "gcbf") and "checkpoints" in p.parts:
            from maicbf_env.policies import make

            env = parallel_env(n_agents=8, world="empty" if "empty" in p.name else "maze", max_steps=50)
            pol = make(method, env, path=p)
            pol.reset(8, seed=0)
        else:
            continue
        out[str(p.relative_to(ROOT))] = action_hash(pol, env)
    return out


def training_runs(tmp: Path) -> dict:
    from maicbf_env.cli import cmd_train
    from maicbf_env.learning.ma_icbf_vector import main as vector_main

    out = {}
    for name, argv in RUNS.items():
        d = tmp / name.replace(" ", "_")
        torch.manual_seed(0)
        rc = cmd_train([*argv, "--out", str(d)])
        if rc:
            raise SystemExit(f"{name}: exit {rc}")
        out[name] = state_hash(d / FINAL.get(name, "final.pt"))
        print(f"{name}: {out[name][:16]}", file=sys.stderr)
    d = tmp / "vector"
    torch.manual_seed(0)
    vector_main([*VECTOR, "--out", str(d)])
    out["ma-icbf vector"] = state_hash(d / "final.pt")
    print(f"ma-icbf vector: {out['ma-icbf vector'][:16]}", file=sys.stderr)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="JSON file for the fingerprints")
    p.add_argument("--compare", default=None, help="an earlier JSON: report every difference, exit 1 on any")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        res = {"training": training_runs(Path(tmp)), "checkpoint_actions": checkpoint_actions()}
    Path(a.out).write_text(json.dumps(res, indent=1, sort_keys=True))
    print(f"wrote {a.out}: {len(res['training'])} training runs, {len(res['checkpoint_actions'])} checkpoints")
    if a.compare:
        ref = json.loads(Path(a.compare).read_text())
        diffs = [
            f"{sec}/{k}: {ref[sec].get(k)} -> {v}"
            for sec in res
            for k, v in res[sec].items()
            if ref.get(sec, {}).get(k) != v
        ]
        diffs += [f"{sec}/{k}: missing now" for sec in ref for k in ref[sec] if k not in res.get(sec, {})]
        print("identical to " + a.compare if not diffs else "DIFFERENT:\n  " + "\n  ".join(diffs))
        return 1 if diffs else 0
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
