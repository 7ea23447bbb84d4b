"""Hand-made climb rules on k(x), the reference the fitted climb convention is read against.

    python benchmarks/hand_climb_rules.py --world maze --n 1024 --steps 1000 --seeds 0 \\
        --rules nominal lift split2 split2xy split4 spread split2full

While in transit (its waypoint is not its goal, or its goal is at least 2 m away horizontally, as the
learned conventions) k(x) aims at an altitude given by the heading's layer k (dominant axis: +x 0,
+y 1, -x 2, -y 3, ``heading_layer``) and the agent's own goal altitude z_g (s = its place in the band
of goals, 0..1):

* ``lift``: z_g + 1.2 m for every heading (everyone above the parked band, each at its own altitude);
* ``split2``: z_g + 1.25 m for +x and +y, z_g for -x and -y (opposite flows one band apart, each
  flow keeping the swarm's spread of altitudes);
* ``split2xy``: the same for +x and -y;
* ``split4``: four sub-bands of the free air 0.3-2.78 m by heading, s spread inside each;
* ``spread``: 0.3 + s (2.78 - 0.3) for every heading (the spread stretched over all the air);
* ``split2full``: +x / +y in the upper half of the air, -x / -y in the lower, s spread inside.

One line per (rule, seed) through ``rollout`` with the wrapper (mpc-icbf), as ``screen_ma_icbf.py``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from maicbf_env.controllers import NominalPolicy, heading_layer, in_transit
from maicbf_env.runner import make_env
from maicbf_env.scenarios import filter_episode, screen_line

RULES = ("nominal", "lift", "split2", "split2xy", "split4", "spread", "split2full")


class HandClimbPolicy(NominalPolicy):
    """k(x) aiming at the altitude of one of the rules above while in transit."""

    name = "hand-climb"

    def __init__(self, env, rule: str, until: float = 2.0, air: tuple[float, float] = (0.3, 2.78)):
        super().__init__(env)
        if rule not in RULES[1:]:
            raise ValueError(f"rule must be one of {RULES[1:]}, got {rule!r}")
        self.rule, self.until, self.air = rule, float(until), air
        self.bind(env)

    def bind(self, env) -> "HandClimbPolicy":
        """Read the goal altitudes of the env it acts in (``rollout`` binds it, ``as_policy``)."""
        self._swarm = env.unwrapped.swarm
        return self

    def _altitude(self, k, z_goal):
        lo, hi = self.air
        band = self._swarm.config.z_band
        s = np.clip((z_goal - band[0]) / (band[1] - band[0]), 0.0, 1.0)
        if self.rule == "lift":
            return z_goal + 1.2
        if self.rule == "split2":
            return z_goal + 1.25 * ((k == 0) | (k == 1))
        if self.rule == "split2xy":
            return z_goal + 1.25 * ((k == 0) | (k == 3))
        if self.rule == "split4":
            return lo + (k + s) * (hi - lo) / 4
        if self.rule == "spread":
            return lo + s * (hi - lo)
        mid = 0.5 * (lo + hi)  # split2full
        return np.where((k == 0) | (k == 1), mid + 0.05 + s * (hi - mid - 0.05), lo + s * (mid - 0.05 - lo))

    def act(self, obs):
        x = self.layout.own_state(obs).astype(float)
        wp = self.layout.waypoint_rel(obs).astype(float).copy()
        z_goal = self._swarm.goals[:, 2]
        if len(z_goal) != len(obs):
            raise ValueError(f"hand climb rule: {len(obs)} observations for an env of {len(z_goal)} agents")
        goal_err = self.layout.goal_error(obs).astype(float)  # p - goal
        transit = in_transit(wp, goal_err, self.until)
        z = self._altitude(heading_layer(wp[:, 0], wp[:, 1]), z_goal)
        wp[:, 2] = np.where(transit, z - (z_goal + goal_err[:, 2]), wp[:, 2])
        return self.model.nominal(-wp, x)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--world", choices=["maze", "empty", "paper_maze"], default="maze")
    p.add_argument("--n", type=int, default=256)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--rules", nargs="+", choices=RULES, default=list(RULES))
    a = p.parse_args(argv)
    for rule in a.rules:
        for s in a.seeds:
            t0 = time.perf_counter()
            if rule == "nominal":
                pol = "nominal"
            else:
                env, _ = make_env({"n_agents": a.n, "world": a.world, "max_steps": a.steps}, None)
                pol = HandClimbPolicy(env, rule)  # rollout binds it to the episode's env
                env.close()
            r = filter_episode(a.n, a.world, pol, "mpc-icbf", s, a.steps)
            print(screen_line(a.world, a.n, rule, s, r, time.perf_counter() - t0, width=12), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
