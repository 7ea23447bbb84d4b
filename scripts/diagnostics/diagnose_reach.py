"""Where does a controller + ``ICBFSafetyWrapper`` lose its reach?

    python scripts/diagnostics/diagnose_reach.py --n 256 --steps 2000 --seeds 0 --world maze \\
        --variants alone full walls pairs --out benchmarks/results/diagnose_reach_nominal.json

Runs one controller (``--policy nominal`` = k(x), or an ma-icbf checkpoint) through ``rollout`` in
several filter variants and measures, per agent-step, why the agent is slow:

* ``alone``: no filter (agents pass through each other and walls: a ceiling, not a method);
* ``full``: the MPC-ICBF filter as shipped;
* ``walls``: the same filter with its agent-pair rows removed (walls, floor, ceiling only);
* ``pairs``: the same filter with its wall rows removed (agent pairs, floor, ceiling only).

``walls`` and ``pairs`` are diagnostic counterfactuals (they are not safe): the reach they lose
against ``alone`` is the cost of that kind of row on its own.  For ``full`` the script also tags
every trigger with the kinds of row its proposal violated (agent pair / wall / floor-ceiling),
every backup brake with the kind of row that caused it, and every agent-step with where the agent
is: behind an agent (a neighbour ahead along its route within 0.7 m), near a wall (< 0.3 m;
corridor centre 0.575 m), in a junction cell (3-4 open sides), or in a free corridor cell.
The rows are tagged by wrapping the filter's row kernels (``kernels.pair_rows`` / ``wall_rows`` /
``plane_rows``) for this process only; nothing in the package changes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from maicbf_env.env import parallel_env
from maicbf_env.runner import rollout
from maicbf_env.wrappers import FilterConfig, ICBFSafetyWrapper

KINDS = ("pair", "wall", "plane")
PLACES = ("behind_agent", "near_wall", "junction", "corridor")


class RowTap:
    """Wraps the filter's row kernels: tags each row with its kind, records which kind made an
    agent brake, and optionally drops one kind of row (the counterfactual variants)."""

    def __init__(self, drop: str | None = None):
        from maicbf_env.wrappers.safety import kernels, rows

        self.kernels, self.rows_mod, self.drop = kernels, rows, drop
        self.orig = (kernels.pair_rows, kernels.wall_rows, kernels.plane_rows)
        self.orig_build = rows.ConstraintBuilder.build
        self.kind_of_row = np.zeros(0, np.int8)
        self.brake_kind = None
        self.viol = None
        self._seen = []

    def _brake(self, k, after, before):
        # the filter's warm-up calls the kernels on tiny made-up swarms outside any build
        if self.brake_kind is not None and len(after) == len(self.brake_kind):
            self.brake_kind[:, k] |= after & ~before

    def install(self):
        K, tap = self.kernels, self
        pair0, wall0, plane0 = self.orig

        def pair_rows(*a):
            if tap.drop == "pair":
                return []
            b = a[-3].copy()
            out = pair0(*a)
            tap._seen.extend((0, len(p[0])) for p in out)
            tap._brake(0, a[-3], b)
            return out

        def wall_rows(*a):
            if tap.drop == "wall":
                e = np.zeros(0, np.int64)
                return e, e, np.zeros((0, a[15].shape[2])), np.zeros(0)
            b = a[-3].copy()
            out = wall0(*a)
            tap._seen.append((1, len(out[0])))
            tap._brake(1, a[-3], b)
            return out

        def plane_rows(*a):
            b = a[-2].copy()
            out = plane0(*a)
            tap._seen.append((2, len(out[0])))
            tap._brake(2, a[-2], b)
            return out

        def build(builder, x, L, U, tree):
            tap._seen = []
            tap.brake_kind = np.zeros((len(x), 3), bool)
            out = tap.orig_build(builder, x, L, U, tree)
            lens = [(k, n) for k, n in tap._seen if n]
            tap.kind_of_row = (
                np.repeat([k for k, _ in lens], [n for _, n in lens]).astype(np.int8) if lens else np.zeros(0, np.int8)
            )
            assert len(tap.kind_of_row) == len(out.rows.agent), "row tagging out of step with the builder"
            return out

        K.pair_rows, K.wall_rows, K.plane_rows = pair_rows, wall_rows, plane_rows
        self.rows_mod.ConstraintBuilder.build = build

        from maicbf_env.wrappers.safety.filter import SafetyFilter

        self.orig_violated = SafetyFilter._violated

        def violated(filt, rows, delta):
            tol = filt.config.feasibility_tolerance
            g = rows.values(delta) < -tol  # the clipped proposal's violated rows (first call per step)
            v = np.zeros((len(delta), 3), bool)
            for k in range(3):
                sel = g & (tap.kind_of_row == k)
                v[rows.agent[sel], k] = True
            tap.viol = v
            return tap.orig_violated(filt, rows, delta)

        SafetyFilter._violated = violated
        return self

    def uninstall(self):
        from maicbf_env.wrappers.safety.filter import SafetyFilter

        self.kernels.pair_rows, self.kernels.wall_rows, self.kernels.plane_rows = self.orig
        self.rows_mod.ConstraintBuilder.build = self.orig_build
        SafetyFilter._violated = self.orig_violated


def cell_degree(world) -> np.ndarray | None:
    """Open sides of every maze cell (tree degree), or None outside the perfect maze."""
    tree = getattr(world, "maze_tree", None)
    if tree is None:
        return None
    par = tree["parent"]
    n = len(par)
    deg = np.zeros(n, np.int64)
    child = np.flatnonzero(par != np.arange(n))
    np.add.at(deg, child, 1)
    np.add.at(deg, par[child], 1)
    return deg


def run(n, world, policy, variant, seed, steps):
    env = parallel_env(n_agents=n, world=world, max_steps=steps)
    tap = None
    if variant != "alone":
        tap = RowTap(drop={"full": None, "walls": "pair", "pairs": "wall"}[variant]).install()
        env = ICBFSafetyWrapper(env, config=FilterConfig(mode="mpc-icbf"))
    sw = env.unwrapped.swarm
    lay = sw.layout
    T = steps
    rec = {k: np.zeros((T, n), np.float32) for k in ("speed", "progress")}
    recb = {k: np.zeros((T, n), bool) for k in ("reached", "triggered", "backup", "modified")}
    rec_place = np.zeros((T, n), np.int8)
    rec_viol = np.zeros((T, n, 3), bool)
    rec_brake = np.zeros((T, n, 3), bool)
    rec_corr = np.zeros((T, n), np.float32)
    rec_flow = np.zeros((T, n), np.int8)  # 0 nobody ahead, 1 oncoming, 2 same way, 3 slow/crossing
    state = {"prev": None, "deg": None}

    def on_step(t, res):
        info = res.info
        rem = sw.remaining
        if state["prev"] is None:
            state["prev"] = rem
            state["deg"] = cell_degree(sw.world)
        rec["progress"][t] = state["prev"] - rem
        state["prev"] = rem
        rec["speed"][t] = np.linalg.norm(sw.velocities[:, :2], axis=1)
        recb["reached"][t] = info["reached"]
        s = lay.structured(res.obs)
        wp = s.waypoint[:, :2]
        wn = wp / np.maximum(np.linalg.norm(wp, axis=1, keepdims=True), 1e-9)
        rel = s.neighbours[..., list(lay.pos_idx)][..., :2]
        ahead = np.einsum("nkd,nd->nk", rel, wn)
        dist = np.linalg.norm(rel, axis=-1)
        close = (ahead > 0.1) & (dist < 0.7) & s.neighbour_mask
        behind = close.any(1)
        # the closest such neighbour: oncoming (its velocity against my route), same way, or neither
        vrel = s.neighbours[..., list(sw.model.vel_idx)][..., :2]
        v_own = s.own[:, list(sw.model.vel_idx)][:, :2]
        vj = np.einsum("nkd,nd->nk", vrel + v_own[:, None, :], wn)
        dmask = np.where(close, dist, np.inf)
        kmin = np.argmin(dmask, axis=1)
        vjk = vj[np.arange(n), kmin]
        rec_flow[t] = np.where(~behind, 0, np.where(vjk < -0.03, 1, np.where(vjk > 0.03, 2, 3)))
        near_wall = info["min_wall_distance"] < 0.3
        place = np.full(n, 3, np.int8)
        if state["deg"] is not None:
            # the maze tree is indexed i * g + j (i along x) of the cell grid
            g = int(round(np.sqrt(len(state["deg"]))))
            ij = np.clip((sw.positions[:, :2] / sw.world.cell_size).astype(int), 0, g - 1)
            junction = state["deg"][ij[:, 0] * g + ij[:, 1]] >= 3
            place[junction] = 2
        place[near_wall] = 1
        place[behind] = 0
        rec_place[t] = place
        if tap is not None:
            recb["triggered"][t] = info["filter_triggered"]
            recb["backup"][t] = info["filter_backup"]
            recb["modified"][t] = info["filter_modified"]
            rec_corr[t] = info["filter_correction"]
            if tap.viol is not None:
                rec_viol[t] = tap.viol
                tap.viol = None
            rec_brake[t] = tap.brake_kind

    t0 = time.perf_counter()
    try:
        r = rollout(env, policy, steps=steps, seed=seed, on_step=on_step)
    finally:
        if tap is not None:
            tap.uninstall()
        env.close()
    done = r.steps
    out = {
        "variant": variant,
        "seed": seed,
        "steps": done,
        "wall_s": time.perf_counter() - t0,
        "reach_rate": r.metrics["reach_rate"],
        "collision_avoidance_pct": r.metrics["collision_avoidance_pct"],
        "deadlocks": r.metrics["deadlocks"],
        "triggers": r.metrics.get("mpc_icbf_triggers", 0),
    }
    active = ~recb["reached"][:done]
    active[0] = False  # step 0 has no progress reference
    sp = rec["speed"][:done][active]
    pr = rec["progress"][:done][active]
    out["active_agent_steps"] = int(active.sum())
    out["mean_speed"] = float(sp.mean())
    out["mean_progress_per_s"] = float(pr.mean() / sw.model.dt)
    out["speed_hist"] = np.histogram(sp, bins=[0, 0.02, 0.05, 0.1, 0.15, 0.18, 0.2, 1.0])[0].tolist()
    pl = rec_place[:done][active]
    fla = rec_flow[:done][active]
    out["flow"] = {
        f: {
            "frac": float((fla == k).mean()),
            "progress_per_s": float(pr[fla == k].mean() / sw.model.dt) if (fla == k).any() else None,
        }
        for k, f in enumerate(("none", "oncoming", "same_way", "slow_or_crossing"))
    }
    out["place"] = {}
    for k, name in enumerate(PLACES):
        sel = pl == k
        d = {
            "frac": float(sel.mean()),
            "progress_per_s": float(pr[sel].mean() / sw.model.dt) if sel.any() else None,
            "speed": float(sp[sel].mean()) if sel.any() else None,
        }
        if tap is not None:
            d["triggered_frac"] = float(recb["triggered"][:done][active][sel].mean()) if sel.any() else None
        out["place"][name] = d
    if tap is not None:
        trig = recb["triggered"][:done] & active
        viol = rec_viol[:done][trig]
        out["trigger_kinds"] = {
            "agent_steps": int(trig.sum()),
            "pair_only": int((viol[:, 0] & ~viol[:, 1] & ~viol[:, 2]).sum()),
            "wall_only": int((~viol[:, 0] & viol[:, 1] & ~viol[:, 2]).sum()),
            "pair_and_wall": int((viol[:, 0] & viol[:, 1]).sum()),
            "plane_any": int(viol[:, 2].sum()),
            "none_tagged": int((~viol.any(1)).sum()),
        }
        br = recb["backup"][:done] & active
        bk = rec_brake[:done][br]
        out["backup"] = {
            "agent_steps": int(br.sum()),
            "by_pair": int(bk[:, 0].sum()),
            "by_wall": int(bk[:, 1].sum()),
            "by_plane": int(bk[:, 2].sum()),
            "other": int((~bk.any(1)).sum()),
        }
        mod = recb["modified"][:done] & active
        out["modified"] = {
            "agent_steps": int(mod.sum()),
            "triggered": int((mod & trig).sum()),
            "backup": int((mod & br & ~trig).sum()),
            "box_only": int((mod & ~trig & ~br).sum()),
        }
        corr = rec_corr[:done]
        out["correction_sum"] = {
            "triggered": float(corr[trig].sum()),
            "backup": float(corr[br & ~trig].sum()),
            "box_only": float(corr[mod & ~trig & ~br].sum()),
        }
        flows = ("none", "oncoming", "same_way", "slow_or_crossing")
        fl = rec_flow[:done]
        out["trigger_flow"] = {f: int((trig & (fl == k)).sum()) for k, f in enumerate(flows)}
        out["backup_flow"] = {f: int((br & (fl == k)).sum()) for k, f in enumerate(flows)}
        out["correction_flow"] = {f: float(corr[mod & (fl == k)].sum()) for k, f in enumerate(flows)}
        # triggers by place
        out["trigger_place"] = {name: int((trig & (rec_place[:done] == k)).sum()) for k, name in enumerate(PLACES)}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", default="nominal", help="'nominal' or an ma-icbf checkpoint path")
    p.add_argument("--n", type=int, default=256)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--world", default="maze", choices=["maze", "empty", "paper_maze"])
    p.add_argument(
        "--variants",
        nargs="+",
        default=["alone", "full", "walls", "pairs"],
        choices=["alone", "full", "walls", "pairs"],
    )
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    if a.policy == "nominal":
        pol = "nominal"
    else:
        from maicbf_env.learning.ma_icbf import load_policy

        pol = load_policy(path=a.policy)
    rows = []
    for s in a.seeds:
        for v in a.variants:
            r = run(a.n, a.world, pol, v, s, a.steps)
            r.update(policy=a.policy, world=a.world, n=a.n)
            rows.append(r)
            print(json.dumps(r), flush=True)
            if a.out:
                Path(a.out).write_text("\n".join(json.dumps(x) for x in rows) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
