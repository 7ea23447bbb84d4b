"""Soak of the safety claim: adversarial agent-steps through ``ICBFSafetyWrapper``, checked independently.

    nice -n 10 python benchmarks/soak.py --budget-s 2700          # runs (or resumes) the soak
    python benchmarks/soak.py --summary                            # only rewrite the summary
    python -m maicbf_env.soak --journal J --out S                  # the same, anywhere

The checker and the attack families live in the package (``maicbf_env.soak``) so that the tests run
a slice of them; ``benchmarks/soak.py`` is the command that writes the committed results.

Every step of every episode is checked by ``Checker``, which shares no code with the filter:

* its own zero-order hold: ``A_d = sum (A_c dt)^k / k!``, ``B_d = sum A_c^k B_c dt^(k+1) / (k+1)!``
  (the models are nilpotent chains of integrators, so the sums are exact), built from the model's
  continuous matrices only;
* the applied command recovered from the state, ``u = B_d^+ (x_{t+1} - A_d x_t)``, with the residual
  of ``x_{t+1} = A_d x_t + B_d u`` checked, and ``|u| <= u_limit`` componentwise;
* distances at the step and at ``substeps - 1`` instants inside it (its own ZOH over a fraction of
  dt with the recovered command): pairs from a fresh cKDTree (>= 2r), walls from the world's boxes
  by its own point-box distance (>= r), altitude within ``[r, H - r]`` (quadrotor);
* the env's flags (collisions, input violations, ``filter_assumption_violated``) must stay False;
* every backup must be reported: an agent whose applied command is the backup law's input
  (``-F x`` clipped to its envelope box or to the limits) while its (Box-clipped) proposal differs,
  and whose ``filter_backup`` is False, is an *unreported backup*.

Attack families (``families()``): omniscient rams at the nearest agent, wall seekers, bang-bang
noise, resonance oscillators, huge finite proposals (1e6 and 1.79e308, clipped by the env's Box),
altitude seekers, mixed swarms, both dynamics, the three worlds, 4 to 10,000 agents, long episodes,
the ``nn+mpc`` mode, the ICBF input mode, the numpy kernels, inner ParallelEnv wrappers composed
under the filter (an action transform that doubles the proposal, the dict API, and a second
``ICBFSafetyWrapper`` that must be refused), and many scenes of a ``vector_env`` in one filter call
(each scene checked in its own coordinates, through auto-resets).

The soak runs in chunks (one episode each) round-robin over the families, appending each finished
chunk to a JSONL journal (``benchmarks/results/soak_journal.jsonl``); a rerun skips what the journal
holds, so it resumes after an interruption.  The summary (``benchmarks/results/soak.json``) holds
what the journal holds: ``agent_steps`` is the count of checked agent-steps, never the target.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import platform
import sys
import time
import warnings

import numpy as np

import maicbf_env
from maicbf_env.wrappers import FilterConfig, ICBFSafetyWrapper
from .soak_checker import Attacker, Checker, DoubleActions  # (moved there)

RESULTS = pathlib.Path("benchmarks") / "results"  # relative to the working directory (the checkout)
TARGET = 100_000_000


# --------------------------------------------------------------------------- families
def _fam(
    name,
    n,
    steps,
    episodes,
    world="empty",
    dynamics="quadrotor",
    attack="ram",
    mode="mpc-icbf",
    area=None,
    compose=False,
    scenes=0,
    **filter_kwargs,
):
    return dict(
        name=name,
        n=n,
        steps=steps,
        episodes=episodes,
        world=world,
        dynamics=dynamics,
        attack=attack,
        mode=mode,
        area=area,
        compose=compose,
        filter=filter_kwargs,
        scenes=scenes,
    )


def families(scale: str = "full") -> list[dict]:
    """The attack families; ``scale="slice"``: a few seconds of them (the default tests)."""
    if scale == "slice":
        return [
            _fam("slice_ram_quad_empty", 16, 40, 1, area=3.0),
            _fam("slice_wall_di_maze", 16, 40, 1, world="maze", dynamics="double_integrator", attack="wall"),
            _fam("slice_huge_nnmpc_paper_maze", 16, 30, 1, world="paper_maze", attack="max_float", mode="nn+mpc"),
            _fam("slice_composed_dict_api", 8, 30, 1, area=2.5, attack="random", compose=True),
            _fam("slice_vector_chase_quad_maze", 8, 30, 1, world="maze", attack="chase", scenes=4),
        ]
    fams = []
    for dyn in ("quadrotor", "double_integrator"):
        d = "quad" if dyn == "quadrotor" else "di"
        for world in ("empty", "maze", "paper_maze"):
            for attack in ("ram", "wall", "random", "goal", "mix", "huge"):
                fams.append(_fam(f"{attack}_{d}_{world}_64", 64, 300, 40, world=world, dynamics=dyn, attack=attack))
            fams.append(
                _fam(
                    f"ram_{d}_{world}_4_dense",
                    4,
                    400,
                    40,
                    world=world,
                    dynamics=dyn,
                    area=1.2 if world != "paper_maze" else None,
                )
            )
            fams.append(_fam(f"mix_{d}_{world}_1024", 1024, 300, 12, world=world, dynamics=dyn, attack="mix"))
            fams.append(
                _fam(
                    f"max_float_nnmpc_{d}_{world}_32",
                    32,
                    200,
                    10,
                    world=world,
                    dynamics=dyn,
                    attack="max_float",
                    mode="nn+mpc",
                )
            )
            fams.append(_fam(f"ram_nnmpc_{d}_{world}_256", 256, 200, 6, world=world, dynamics=dyn, mode="nn+mpc"))
            fams.append(
                _fam(
                    f"oscillate_icbf_{d}_{world}_128",
                    128,
                    300,
                    8,
                    world=world,
                    dynamics=dyn,
                    attack="oscillate",
                    input_mode="icbf",
                )
            )
            fams.append(_fam(f"long_goal_{d}_{world}_64", 64, 3000, 3, world=world, dynamics=dyn, attack="goal"))
            fams.append(
                _fam(f"composed_{d}_{world}_32", 32, 200, 10, world=world, dynamics=dyn, attack="random", compose=True)
            )
            fams.append(
                _fam(
                    f"numpy_kernels_{d}_{world}_64",
                    64,
                    200,
                    6,
                    world=world,
                    dynamics=dyn,
                    attack="ram",
                    kernels="numpy",
                )
            )
            # the bulk of the agent-steps: 10,000 agents, long episodes
            fams.append(_fam(f"mix_{d}_{world}_10000", 10000, 400, 10, world=world, dynamics=dyn, attack="mix"))
        fams.append(
            _fam(f"up_{d}_empty_256", 256, 300, 6, attack="up")
            if dyn == "quadrotor"
            else _fam(f"ram_{d}_empty_256_dense", 256, 300, 6, area=11.0, dynamics=dyn)
        )
        fams.append(
            _fam(f"down_{d}_maze_256", 256, 300, 6, world="maze", attack="down")
            if dyn == "quadrotor"
            else _fam(f"wall_{d}_maze_256", 256, 300, 6, world="maze", attack="wall", dynamics=dyn)
        )
        # many scenes in one filter call (vector_env): 64 scenes of 16, random and chasing proposals,
        # through the auto-resets (new mazes mid-run); the claim checked in each scene's coordinates
        for world in ("empty", "maze"):
            fams.append(
                _fam(
                    f"vector_chase_{d}_{world}_64x16", 16, 400, 4, world=world, dynamics=dyn, attack="chase", scenes=64
                )
            )
    return fams


class _SceneView:
    """One scene of a VectorSwarm as the checker sees a swarm: its rows of the state, its world."""

    def __init__(self, vs, k: int):
        self.vs, self.rows = vs, slice(k * vs.n, (k + 1) * vs.n)
        self.k = k
        self.model, self.config = vs.model, vs.config

    @property
    def world(self):
        return self.vs.scenes[self.k].world

    @property
    def state(self):
        return self.vs.state[self.rows]


def run_vector_chunk(fam: dict, chunk: int) -> dict:
    """A chunk of a vector family: ``scenes`` scenes of ``n`` agents, one ICBFSafetyWrapper over the
    vector_env, every scene checked on its own by its own Checker."""
    seed = 1000 * chunk + sum(map(ord, fam["name"])) % 997
    E, n = fam["scenes"], fam["n"]
    kwargs = dict(n_agents=n, world=fam["world"], dynamics=fam["dynamics"], max_steps=fam["steps"] // 2)
    venv = maicbf_env.vector_env(E, **kwargs)  # auto-reset: two episodes per chunk, new worlds between
    env = ICBFSafetyWrapper(venv, config=FilterConfig(mode=fam["mode"], **fam["filter"]))
    refused = True
    try:
        ICBFSafetyWrapper(venv, mode="off")
        refused = False
    except ValueError:
        pass
    t0 = time.perf_counter()
    obs, _ = env.reset(seed=seed)
    vs = venv.swarm
    rng = np.random.default_rng(seed)
    lo, hi = vs.action_bounds()
    views = [_SceneView(vs, k) for k in range(E)]
    checkers = [Checker(v) for v in views]
    for c in checkers:
        c._positions(c.sw.state[:, c.pos_idx], c._walls(), "reset")
    lay = vs.layout
    for t in range(fam["steps"]):
        x_prev = vs.state.copy()
        if t % 2:
            u = rng.uniform(lo, hi, (E * n, len(lo)))
        else:  # full thrust at the nearest neighbour in the observation (or the nearest wall)
            flat = obs.reshape(E * n, -1)
            rel = lay.neighbour_block(flat)[:, 0, list(vs.model.pos_idx)][:, : len(lo)].astype(float)
            u = np.clip(100.0 * rel, lo, hi)
        obs, _, _, trunc, info = env.step(u.reshape(E, n, -1))
        ended = trunc.all(axis=1)
        for k, c in enumerate(checkers):
            if ended[k]:  # this scene was reset within the step: check its last step by its final infos
                fin = info["final_info"]
                c.agent_steps += n
                for key in ("collision_agent", "collision_wall", "input_violation", "filter_assumption_violated"):
                    if key in fin and np.asarray(fin[key][k]).any():
                        c._fail(f"{fam['name']} chunk={chunk} scene={k} step={t + 1}: final info[{key!r}] set")
                c._positions(c.sw.state[:, c.pos_idx], c._walls(), "after reset")
                continue
            sub = {key: np.asarray(v)[k] for key, v in info.items() if key.startswith(("collision", "input", "filter"))}
            c.check(x_prev[views[k].rows], u[views[k].rows], sub, f"{fam['name']} chunk={chunk} scene={k} step={t + 1}")
    agg = dict(
        agent_steps=sum(c.agent_steps for c in checkers),
        violations=sum(c.violations for c in checkers),
        unreported_backups=sum(c.unreported_backups for c in checkers),
        backups_reported=sum(c.backups for c in checkers),
    )
    if not refused:
        agg["violations"] += 1
    first = next((c.first_violation for c in checkers if c.first_violation), None)
    if not refused and first is None:
        first = f"{fam['name']}: a second ICBFSafetyWrapper on the vector_env was accepted"
    return dict(
        family=fam["name"],
        chunk=chunk,
        seed=seed,
        n=E * n,
        steps=fam["steps"],
        **agg,
        filter_backup_counter=int(env.filter_counters.get("backup", 0)),
        min_pair_distance=min(c.min_pair for c in checkers),
        min_wall_distance=min(c.min_wall for c in checkers),
        min_altitude_margin=min(c.min_alt_margin for c in checkers),
        max_input_ratio=max(c.max_input_ratio for c in checkers),
        first_violation=first,
        wall_s=time.perf_counter() - t0,
    )


# --------------------------------------------------------------------------- one chunk
def run_chunk(fam: dict, chunk: int) -> dict:
    if fam.get("scenes"):
        return run_vector_chunk(fam, chunk)
    seed = 1000 * chunk + sum(map(ord, fam["name"])) % 997
    kwargs = dict(n_agents=fam["n"], world=fam["world"], dynamics=fam["dynamics"], max_steps=fam["steps"])
    if fam["area"] is not None:
        kwargs["area_size"] = fam["area"]
    base = maicbf_env.parallel_env(**kwargs)
    inner = DoubleActions(base) if fam["compose"] else base
    env = ICBFSafetyWrapper(inner, config=FilterConfig(mode=fam["mode"], **fam["filter"]))
    refused = True
    if fam["compose"]:
        try:
            ICBFSafetyWrapper(base, mode="off")
            refused = False
        except ValueError:
            pass
    t0 = time.perf_counter()
    env.reset(seed=seed)
    sw = env.swarm
    chk = Checker(sw)
    chk._positions(sw.positions, chk._walls(), "reset")
    attack = Attacker(env, fam["attack"], seed)
    names = base.possible_agents
    for t in range(fam["steps"]):
        x_prev = sw.state.copy()
        u = attack()
        where = f"{fam['name']} chunk={chunk} seed={seed} step={t + 1}"
        if fam["compose"]:
            acts = {a: u[i].astype(np.float32) for i, a in enumerate(names)}
            _, _, term, trunc, infos = env.step(acts)
            info = {
                k: np.array([infos[a][k] for a in names])
                for k in (
                    "collision_agent",
                    "collision_wall",
                    "input_violation",
                    "filter_assumption_violated",
                    "filter_backup",
                )
            }
            prop = 2.0 * u.astype(np.float32).astype(float)  # what the inner transform hands on
            done = all(trunc.values()) or all(term.values())
        else:
            res = env.step_array(u)
            info, prop = res.info, u
            done = bool(res.truncated.all() or res.terminated.all())
        chk.check(x_prev, prop, info, where)
        if done:
            break
    if not refused:
        chk._fail(f"{fam['name']}: a second ICBFSafetyWrapper was accepted")
    ctr = env.filter_counters
    return dict(
        family=fam["name"],
        chunk=chunk,
        seed=seed,
        n=fam["n"],
        steps=chk.agent_steps // max(fam["n"], 1),
        agent_steps=chk.agent_steps,
        violations=chk.violations,
        unreported_backups=chk.unreported_backups,
        backups_reported=chk.backups,
        filter_backup_counter=int(ctr.get("backup", 0)),
        min_pair_distance=chk.min_pair,
        min_wall_distance=chk.min_wall,
        min_altitude_margin=chk.min_alt_margin,
        max_input_ratio=chk.max_input_ratio,
        first_violation=chk.first_violation,
        wall_s=time.perf_counter() - t0,
    )


# --------------------------------------------------------------------------- the loop and the journal
def _read_journal(path: pathlib.Path) -> list[dict]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                pass  # a torn last line (killed mid-write): that chunk is run again
    return out


def _num(v):
    return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else v


def summarize(fams: list[dict], entries: list[dict]) -> dict:
    names = {f["name"] for f in fams}
    entries = [e for e in entries if e["family"] in names]
    per = {}
    for f in fams:
        es = [e for e in entries if e["family"] == f["name"]]
        per[f["name"]] = dict(
            n_agents=f["n"],
            world=f["world"],
            dynamics=f["dynamics"],
            attack=f["attack"],
            mode=f["mode"],
            episode_steps=f["steps"],
            chunks_planned=f["episodes"],
            chunks_done=len(es),
            composed=f["compose"],
            filter=f["filter"],
            scenes=f.get("scenes", 0),
            agent_steps=sum(e["agent_steps"] for e in es),
            violations=sum(e["violations"] for e in es),
            unreported_backups=sum(e["unreported_backups"] for e in es),
            backups_reported=sum(e["backups_reported"] for e in es),
            min_pair_distance=_num(min((e["min_pair_distance"] for e in es), default=None)),
            min_wall_distance=_num(min((e["min_wall_distance"] for e in es), default=None)),
        )

    def mn(key):
        vals = [e[key] for e in entries if e[key] is not None and math.isfinite(e[key])]
        return min(vals) if vals else None

    steps = sum(e["agent_steps"] for e in entries)
    return dict(
        benchmark="soak: adversarial agent-steps through ICBFSafetyWrapper, independent checker (benchmarks/soak.py)",
        agent_steps=steps,
        target_agent_steps=TARGET,
        target_reached=steps >= TARGET,
        violations=sum(e["violations"] for e in entries),
        unreported_backups=sum(e["unreported_backups"] for e in entries),
        errors=[f"{e['family']} #{e['chunk']}: {e['error']}" for e in entries if e.get("error")],
        backups_reported=sum(e["backups_reported"] for e in entries),
        min_pair_distance=mn("min_pair_distance"),
        required_pair_distance=0.2,
        min_wall_distance=mn("min_wall_distance"),
        required_wall_distance=0.1,
        min_altitude_margin=mn("min_altitude_margin"),
        max_input_ratio=max((e["max_input_ratio"] for e in entries), default=None),
        first_violation=next((e["first_violation"] for e in entries if e["first_violation"]), None),
        chunks=len(entries),
        wall_s=sum(e["wall_s"] for e in entries),
        families_run=sum(1 for v in per.values() if v["chunks_done"]),
        families_planned=len(fams),
        checker="own ZOH (nilpotent series), command recovered from the state, distances at the step and at "
        "1/3, 2/3 of it, own point-box wall distance, backups matched against -F x clipped",
        machine=dict(python=platform.python_version(), numpy=np.__version__, cpus=os.cpu_count()),
        families=per,
    )


def run(
    fams: list[dict],
    journal: pathlib.Path,
    budget_s: float | None = None,
    out: pathlib.Path | None = None,
    verbose: bool = False,
) -> dict:
    journal = pathlib.Path(journal)
    journal.parent.mkdir(parents=True, exist_ok=True)
    done = {(e["family"], e["chunk"]) for e in _read_journal(journal)}
    t_start = time.perf_counter()
    rounds = max(f["episodes"] for f in fams)
    stop = False
    for k in range(rounds):  # round-robin: every family gets its chunk k before any gets k + 1
        for f in fams:
            if k >= f["episodes"] or (f["name"], k) in done:
                continue
            if budget_s is not None and time.perf_counter() - t_start > budget_s:
                stop = True
                break
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                try:
                    e = run_chunk(f, k)
                except Exception as err:  # recorded, never hidden: the summary counts them as errors
                    e = dict(
                        family=f["name"],
                        chunk=k,
                        seed=None,
                        n=f["n"],
                        steps=0,
                        agent_steps=0,
                        violations=0,
                        unreported_backups=0,
                        backups_reported=0,
                        filter_backup_counter=0,
                        min_pair_distance=None,
                        min_wall_distance=None,
                        min_altitude_margin=None,
                        max_input_ratio=0.0,
                        first_violation=None,
                        wall_s=0.0,
                        error=f"{type(err).__name__}: {err}",
                    )
            with open(journal, "a") as fh:
                fh.write(json.dumps(e) + "\n")
                fh.flush()
                os.fsync(fh.fileno())
            done.add((f["name"], k))
            if verbose and e.get("error"):
                print(f"{e['family']} #{k}: ERROR {e['error']}", flush=True)
            elif verbose:
                print(
                    f"{e['family']} #{k}: {e['agent_steps']} agent-steps, {e['violations']} violations, "
                    f"{e['unreported_backups']} unreported, min pair {e['min_pair_distance']:.4f}, "
                    f"{e['wall_s']:.1f} s",
                    flush=True,
                )
            if out is not None:  # the summary follows the journal chunk by chunk
                _write(out, summarize(fams, _read_journal(journal)))
        if stop:
            break
    summary = summarize(fams, _read_journal(journal))
    if out is not None:
        _write(out, summary)
    return summary


def _write(path, summary):
    tmp = pathlib.Path(str(path) + ".tmp")
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    os.replace(tmp, path)


def main(argv=None, results: pathlib.Path = RESULTS):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget-s", type=float, default=None, help="stop starting chunks after this many seconds")
    ap.add_argument("--journal", default=str(results / "soak_journal.jsonl"))
    ap.add_argument("--out", default=str(results / "soak.json"))
    ap.add_argument("--scale", choices=("full", "slice"), default="full")
    ap.add_argument("--summary", action="store_true", help="only rewrite the summary from the journal")
    a = ap.parse_args(argv)
    fams = families(a.scale)
    if a.summary:
        s = summarize(fams, _read_journal(pathlib.Path(a.journal)))
        _write(a.out, s)
    else:
        s = run(fams, a.journal, a.budget_s, pathlib.Path(a.out), verbose=True)
    print(json.dumps({k: v for k, v in s.items() if k != "families"}, indent=2))
    return 0 if s["violations"] == 0 and s["unreported_backups"] == 0 and not s["errors"] else 1


if __name__ == "__main__":
    sys.exit(main())
