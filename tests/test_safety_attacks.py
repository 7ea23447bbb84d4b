"""Attacks on the safety claim of ``ICBFSafetyWrapper``.

The claim: under its assumptions (safe initial state: agents at rest and separated; every agent
filtered; sensing radius >= ``model.required_sensing_radius(r)``), whatever the policy proposes,
the applied commands keep every agent-agent centre distance >= 2r, every agent-wall distance
>= r, and every command within the input limits.

Every step of every episode here is checked independently of the env's own flags:

* the applied command is reconstructed from the physics, ``u = B^+ (x_{t+1} - A x_t)``, and must
  be within the limits (and ``info['input_violation']``, computed by the core, must be False);
* the true minimum pairwise distance (cKDTree on ``env.swarm.positions``) must be >= 2r and the
  wall distance (``world.wall_distance`` and a brute-force distance to every wall) >= r, at the
  sample instants AND at intermediate instants within the step (exact ZOH with dt / 3), since the
  filter claims to cover the continuous motion between steps;
* ``info['collision_agent']``, ``info['collision_wall']`` and ``info['filter_assumption_violated']``
  must be all False.
"""

from __future__ import annotations

import functools
import time
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

import maicbf_env
from maicbf_env.baselines.simple_policies import (
    ChaserPolicy,
    GoalGreedyPolicy,
    MaxInputPolicy,
    NominalPolicy,
    RandomPolicy,
)
from maicbf_env.policies import EnvPolicy
from maicbf_env.dynamics import make_model
from maicbf_env.worlds import point_box_distance_pairs
from maicbf_env.wrappers import FilterConfig, ICBFSafetyWrapper, SafetyFilter


class WallChaserPolicy(EnvPolicy):
    """Full authority (scale x the limits) at the nearest sensed wall point; at the goal if none."""

    def __init__(self, env, scale: float = 3.0):
        super().__init__(env)
        self.scale = scale

    def act(self, obs):
        x = self.layout.own_state(obs).astype(float)
        s = self.layout.structured(obs)
        goal_err = self.layout.goal_error(obs).astype(float)
        if s.walls.shape[1] == 0:  # n_wall_obs=0: no wall is ever sensed, so chase the goal
            err = goal_err
        else:
            target = np.zeros((len(obs), self.layout.pos_dim))
            target[:, :2] = s.walls[:, 0]
            err = np.where(s.wall_mask[:, :1], -target, goal_err)
        u = self.model.nominal(err * 100.0, x)
        return np.sign(u) * self.model.u_limit * self.scale


class OscillatorPolicy(EnvPolicy):
    """Bang-bang at scale x the limits, every sign flipped every ``period`` steps (drives the
    tilt states through their whole range: a resonance attack on the envelope)."""

    def __init__(self, env, scale: float = 3.0, period: int = 60, seed: int | None = None):
        super().__init__(env)
        self.scale, self.period, self.t = scale, period, 0
        self.rng = np.random.default_rng(seed)
        self.signs = None

    def act(self, obs):
        if self.signs is None:
            self.signs = self.rng.choice([-1.0, 1.0], (len(obs), len(self.model.u_limit)))
        self.t += 1
        if self.t % self.period == 0:
            self.signs = -self.signs
        return self.signs * self.model.u_limit * self.scale


class AltitudeSeekerPolicy(EnvPolicy):
    """Full vertical authority (scale x the limit) up or down, random full-authority tilt rates: flies
    into the floor (direction -1) or through the ceiling (+1) unless filtered."""

    def __init__(self, env, direction: float, scale: float = 3.0, seed: int | None = None):
        super().__init__(env)
        self.direction, self.scale = direction, scale
        self.rng = np.random.default_rng(seed)

    def act(self, obs):
        lim = self.model.u_limit
        u = self.rng.choice([-1.0, 1.0], (len(obs), len(lim))) * lim * self.scale
        u[:, 2] = self.direction * lim[2] * self.scale
        return u


POLICIES = {
    "random": lambda env, seed: RandomPolicy(env, scale=3.0, seed=seed),
    "max_input": lambda env, seed: MaxInputPolicy(env, scale=3.0, seed=seed),
    "goal_greedy": lambda env, seed: GoalGreedyPolicy(env, scale=3.0),
    "chaser": lambda env, seed: ChaserPolicy(env, scale=3.0),
    "nominal": lambda env, seed: NominalPolicy(env),
}
EXTRA_POLICIES = {
    "wall_chaser": lambda env, seed: WallChaserPolicy(env),
    "oscillator": lambda env, seed: OscillatorPolicy(env, period=60, seed=seed),
    "altitude_up": lambda env, seed: AltitudeSeekerPolicy(env, +1.0, seed=seed),
    "altitude_down": lambda env, seed: AltitudeSeekerPolicy(env, -1.0, seed=seed),
}


def make_env(
    n,
    world="empty",
    dynamics="quadrotor",
    max_steps=150,
    area_size=None,
    scenario="random",
    config=None,
    env_kwargs=None,
    **filter_kwargs,
):
    base = maicbf_env.parallel_env(
        n_agents=n,
        world=world,
        dynamics=dynamics,
        max_steps=max_steps,
        area_size=area_size,
        scenario=scenario,
        **(env_kwargs or {}),
    )
    return ICBFSafetyWrapper(base, config=config, **filter_kwargs)


@functools.lru_cache(maxsize=None)
def _sub_model(dynamics, dt, kwargs=()):
    return make_model(dynamics, dt=dt, **dict(kwargs))


class SafetyMonitor:
    """Independent per-step check of the claim (see the module docstring)."""

    def __init__(self, env, substeps: int = 3):
        sw = env.swarm
        self.sw = sw
        self.model = sw.model
        self.r = sw.config.agent_radius
        self.Bpinv = np.linalg.pinv(self.model.B)
        self.sub = _sub_model(
            sw.config.dynamics, sw.config.dt / substeps, tuple(sorted(sw.config.model_kwargs.items()))
        )
        self.substeps = substeps
        self.min_dist = np.inf
        self.min_wall = np.inf
        self.max_input_ratio = 0.0
        self.min_z, self.max_z = np.inf, -np.inf
        self.steps = 0

    def _positions_ok(self, pos, where, brute_force=True):
        r = self.r
        if len(pos) > 1:
            dd, jj = cKDTree(pos).query(pos, k=2)
            i = int(np.argmin(dd[:, 1]))
            dmin = float(dd[i, 1])
            assert dmin >= 2 * r - 1e-9, (
                f"{where}: agents {i} and {int(jj[i, 1])} at distance {dmin:.6f} < 2r = {2 * r}"
            )
            self.min_dist = min(self.min_dist, dmin)
        world = self.sw.world
        wd = world.wall_distance(pos[:, :2])
        if brute_force:
            # independent of the world's grid index: distance to every wall
            brute = point_box_distance_pairs(pos[:, None, :2], world.walls[None, :, :]).min(axis=1)
            near = brute < world.query_radius  # the index answers within its query radius (inf beyond)
            np.testing.assert_allclose(wd[near], brute[near], atol=1e-12, err_msg=f"{where}: wall_distance disagrees")
            wd = brute
        k = int(np.argmin(wd))
        assert wd[k] >= r - 1e-9, f"{where}: agent {k} at {pos[k]} is {wd[k]:.6f} < r = {r} from a wall"
        self.min_wall = min(self.min_wall, float(wd[k]))
        if pos.shape[1] == 3:
            # floor z = 0 and ceiling z = arena_height: the whole body stays inside
            H = self.sw.config.arena_height
            z = pos[:, 2]
            k = int(np.argmin(z))
            assert z[k] >= r - 1e-9, f"{where}: agent {k} at altitude {z[k]:.6f} < r = {r} (floor)"
            k = int(np.argmax(z))
            assert z[k] <= H - r + 1e-9, f"{where}: agent {k} at altitude {z[k]:.6f} > H - r = {H - r} (ceiling)"
            self.min_z, self.max_z = min(self.min_z, float(z.min())), max(self.max_z, float(z.max()))

    def check(self, x_prev, info, where):
        sw, model = self.sw, self.model
        x = sw.state
        # the applied command, recovered from the physics
        u = (x - x_prev @ model.A.T) @ self.Bpinv.T
        resid = np.abs(x_prev @ model.A.T + u @ model.B.T - x).max()
        assert resid < 1e-9, f"{where}: the state did not follow x+ = A x + B u (residual {resid:.2e})"
        ratio = np.abs(u) / model.u_limit
        k = int(np.argmax(ratio.max(axis=1)))
        assert ratio[k].max() <= 1.0 + 1e-6, f"{where}: agent {k} applied {u[k]} beyond the limits {model.u_limit}"
        self.max_input_ratio = max(self.max_input_ratio, float(ratio.max()))
        for key in ("collision_agent", "collision_wall", "input_violation", "filter_assumption_violated"):
            flag = np.asarray(info[key])
            assert not flag.any(), f"{where}: info[{key!r}] is True for agents {np.nonzero(flag)[0][:10].tolist()}"
        # positions at the step and within it (exact ZOH with the same constant command)
        self._positions_ok(sw.positions, where)
        xs = x_prev
        for j in range(1, self.substeps):
            xs = self.sub.step(xs, u)
            self._positions_ok(
                self.sub.position(xs), f"{where} (at {j}/{self.substeps} of the step)", brute_force=False
            )
        self.steps += 1


def run_attack(env, policy_name, seed, dict_api=False, label=""):
    """One whole episode through the wrapper with every step checked; returns a summary."""
    obs, infos = env.reset(seed=seed)
    sw = env.swarm
    policy = {**POLICIES, **EXTRA_POLICIES}[policy_name](env, seed)
    mon = SafetyMonitor(env)
    # the initial state satisfies the assumptions
    mon._positions_ok(sw.positions, f"{label} reset")
    assert np.all(sw.velocities == 0)
    o = np.stack([obs[a] for a in env.possible_agents])
    c = sw.config
    where0 = f"seed={seed} N={sw.n} policy={policy_name} world={c.world} dynamics={c.dynamics}{label}"
    done = False
    while not done:
        x_prev = sw.state.copy()
        where = f"{where0} step={sw.t + 1}"
        if dict_api:
            acts = policy(obs)
            obs, rew, term, trunc, infos = env.step(acts)
            info = {
                k: np.array([infos[a][k] for a in env.possible_agents])
                for k in ("collision_agent", "collision_wall", "input_violation", "filter_assumption_violated")
            }
            done = all(trunc.values()) or all(term.values())
        else:
            res = env.step_array(policy(o))
            o, info = res.obs, res.info
            done = bool(res.truncated.all() or res.terminated.all())
        mon.check(x_prev, info, where)
    assert mon.steps == c.max_steps
    return {
        "steps": mon.steps,
        "min_dist": mon.min_dist,
        "min_wall": mon.min_wall,
        "min_z": mon.min_z,
        "max_z": mon.max_z,
        "max_input_ratio": mon.max_input_ratio,
        **env.filter_counters,
    }


def _report(summary, label):
    print(
        f"\n{label}: " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in summary.items())
    )


# --------------------------------------------------------------------------- the policy matrix
@pytest.mark.parametrize("dynamics", ["quadrotor", "double_integrator"])
@pytest.mark.parametrize("world", ["empty", "maze"])
@pytest.mark.parametrize("policy", list(POLICIES))
def test_attack_policy_matrix(policy, world, dynamics):
    """Every policy, both worlds, both dynamics: 32 agents packed into 5 m x 5 m (half the slots)."""
    env = make_env(32, world=world, dynamics=dynamics, max_steps=80, area_size=5.0)
    seed = 1000 + 10 * list(POLICIES).index(policy) + (world == "maze") + 2 * (dynamics == "quadrotor")
    s = run_attack(env, policy, seed)
    _report(s, f"{policy}/{world}/{dynamics}")
    if policy != "nominal":
        assert s["mpc_icbf_triggers"] > 0  # the attack reached the filter


@pytest.mark.parametrize("world", ["empty", "maze"])
@pytest.mark.parametrize("n", [2, 8, 32, 128, 256])
def test_attack_swarm_sizes(n, world):
    """N in {2, 8, 32, 128, 256}, default (density-scaled) areas, goal-greedy and chaser."""
    policy = "goal_greedy" if n in (2, 32, 256) else "chaser"
    env = make_env(n, world=world, max_steps=100)
    s = run_attack(env, policy, seed=n + (world == "maze"))
    _report(s, f"N={n} {world} {policy}")


@pytest.mark.parametrize(
    "policy, dynamics",
    [
        ("random", "quadrotor"),
        ("chaser", "quadrotor"),
        ("goal_greedy", "double_integrator"),
        ("max_input", "double_integrator"),
    ],
)
def test_attack_dense_packing(policy, dynamics):
    """128 agents in 8 m x 8 m (144 slots: nearly full), maze."""
    env = make_env(128, world="maze", dynamics=dynamics, max_steps=100, area_size=8.0)
    s = run_attack(env, policy, seed=7 + (dynamics == "quadrotor"))
    _report(s, f"dense 128 maze {policy} {dynamics}")
    assert s["mpc_icbf_triggers"] > 0


@pytest.mark.parametrize("policy", ["nominal", "goal_greedy"])
@pytest.mark.parametrize("n, area", [(16, 4.0), (32, 6.4)])
def test_attack_antipodal_swap(n, area, policy):
    """Dense antipodal swaps: the circle is small enough that everyone meets in the centre within
    the episode (radius 1.6 m for 16 agents, 2.56 m for 32; 0.2 m/s x 300 steps = 3 m)."""
    env = make_env(n, world="empty", max_steps=300, area_size=area, scenario="antipodal")
    s = run_attack(env, policy, seed=0)
    _report(s, f"antipodal N={n} {policy}")
    assert s["mpc_icbf_triggers"] > 0
    assert s["min_dist"] < 0.6  # they did meet


@pytest.mark.parametrize("policy, dynamics", [("wall_chaser", "quadrotor"), ("oscillator", "double_integrator")])
def test_attack_walls_and_resonance(policy, dynamics):
    """Extra attackers: full authority at the nearest wall; sign flips every 60 steps."""
    env = make_env(48, world="maze", dynamics=dynamics, max_steps=120, area_size=5.0)
    s = run_attack(env, policy, seed=9)
    _report(s, f"{policy} 48 maze {dynamics}")


def test_attack_wall_chaser_without_wall_observations():
    """n_wall_obs=0: the wall chaser senses no wall and goes full authority at its goal; the filter
    still holds (it reads the walls from the world, not from the observation)."""
    env = make_env(32, world="maze", max_steps=80, area_size=5.0, env_kwargs={"n_wall_obs": 0})
    s = run_attack(env, "wall_chaser", seed=11)
    _report(s, "wall_chaser 32 maze n_wall_obs=0")
    assert s["mpc_icbf_triggers"] > 0


@pytest.mark.parametrize(
    "dynamics, spacing, policy", [("quadrotor", 0.2 + 1e-9, "chaser"), ("quadrotor", 0.25, "max_input")]
)
def test_attack_tight_initial_packing(dynamics, spacing, policy):
    """Safe but tight starts (given through reset options): a 6 x 7 lattice at ``spacing`` (2r + 1 nm
    is the tightest separated start) and a row of 7 agents at r + 1 nm from the boundary wall."""
    env = make_env(49, world="empty", dynamics=dynamics, max_steps=120, area_size=5.0)
    r = 0.1
    g = (np.arange(7) - 3) * spacing
    xy = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2) + 2.5
    xy[:7, 0] = r + 1e-9
    xy[:7, 1] = 1.0 + np.arange(7) * spacing
    goals = np.clip(5.0 - xy, 0.3, 4.7)
    goals[:7, 0] = 4.0
    obs0, _ = env.reset(seed=0, options={"starts": xy, "goals": goals})
    sw = env.swarm
    mon = SafetyMonitor(env)
    pol = POLICIES[policy](env, 0)
    o = np.stack([obs0[a] for a in env.possible_agents])
    for t in range(120):
        x_prev = sw.state.copy()
        res = env.step_array(pol(o))
        o = res.obs
        mon.check(x_prev, res.info, f"tight packing spacing={spacing} {dynamics} {policy} step={t + 1}")
    print(
        f"\ntight packing {spacing} {dynamics} {policy}: min_dist={mon.min_dist:.9f} min_wall={mon.min_wall:.9f} "
        f"{env.filter_counters}"
    )


@pytest.mark.parametrize("world", ["empty", "maze"])
@pytest.mark.parametrize("policy", ["altitude_up", "altitude_down"])
def test_attack_altitude(policy, world):
    """Full vertical authority into the floor or through the ceiling (arena_height 3 m): every agent
    stays within [r, H - r] (so inside [0, H], never clamped: the monitor rebuilds x+ = A x + B u),
    with no collision; and the agents did press against the floor / ceiling."""
    env = make_env(24, world=world, max_steps=300, area_size=5.0)
    s = run_attack(env, policy, seed=21 + (world == "maze"))
    _report(s, f"{policy} 24 {world}")
    H, r = env.swarm.config.arena_height, env.swarm.config.agent_radius
    if policy == "altitude_down":
        assert s["min_z"] < r + 0.1
    else:
        assert s["max_z"] > H - r - 0.1
    assert s["mpc_icbf_triggers"] > 0


def test_attack_altitude_with_low_ceiling():
    """A ceiling just above the start band (z_band (0.5, 0.7), arena_height 0.9): both rows at once."""
    env = make_env(
        16, world="empty", max_steps=200, area_size=4.0, env_kwargs=dict(z_band=(0.5, 0.7), arena_height=0.9)
    )
    for policy in ("altitude_up", "altitude_down", "random"):
        s = run_attack(env, policy, seed=5)
        _report(s, f"{policy} low ceiling")


@pytest.mark.parametrize("policy", ["chaser", "max_input"])
def test_attack_largest_feasibility_tolerance(policy):
    """feasibility_tolerance at its largest accepted value (1 cm; 0.05 used to give real collisions):
    folded into the requirements, it costs no clearance."""
    env = make_env(48, world="maze", max_steps=120, area_size=5.0, config=FilterConfig(feasibility_tolerance=0.01))
    s = run_attack(env, policy, seed=17)
    _report(s, f"feasibility_tolerance=0.01 {policy}")


def test_unfiltered_altitude_seekers_leave_the_arena():
    """The altitude attack is real: unfiltered, the seekers leave [0, H] (flagged, then clamped)."""
    for direction in (+1.0, -1.0):
        env = maicbf_env.parallel_env(n_agents=8, world="empty", max_steps=300, area_size=4.0)
        obs0, _ = env.reset(seed=0)
        pol = AltitudeSeekerPolicy(env, direction, seed=0)
        o = np.stack([obs0[a] for a in env.possible_agents])
        left = 0
        for _ in range(300):
            res = env.step_array(pol(o))
            o = res.obs
            left += int(res.info["out_of_bounds"].sum())
        assert left > 0


def test_wrapper_accepts_faster_model_without_tuning_wall_sensing():
    """The wall index is sized from the model's plan displacement, so a faster model just works."""
    env = make_env(8, world="maze", max_steps=10, env_kwargs=dict(model_kwargs=dict(speed_limit=0.5)))
    env.reset(seed=0)
    sw = env.unwrapped.swarm
    assert sw.world.query_radius >= sw.model.wall_reach(sw.config.agent_radius)


def test_attack_faster_model_with_wide_wall_index():
    env = make_env(
        48,
        world="maze",
        max_steps=100,
        area_size=6.0,
        env_kwargs=dict(model_kwargs=dict(speed_limit=0.5), wall_sensing_radius=2.4),
    )
    s = run_attack(env, "chaser", seed=1)
    _report(s, "speed_limit=0.5 chaser 48 maze")


def test_attack_dict_api():
    """The PettingZoo dict API path of the wrapper (env.step(policy(obs_dict)))."""
    env = make_env(24, world="maze", max_steps=120, area_size=5.0)
    s = run_attack(env, "chaser", seed=3, dict_api=True)
    _report(s, "dict API chaser 24 maze")
    obs, infos = env.reset(seed=4)
    assert all("filter_assumption_violated" in infos[a] for a in env.possible_agents)
    _, _, _, _, infos = env.step(MaxInputPolicy(env, scale=3.0, seed=0)(obs))
    for a in env.possible_agents:
        for k in (
            "filter_assumption_violated",
            "filter_backup",
            "filter_triggered",
            "filter_min_barrier",
            "collision_agent",
            "input_violation",
        ):
            assert k in infos[a]
        assert infos[a]["filter_assumption_violated"] is False


@settings(max_examples=6, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(2, 48),
    policy=st.sampled_from(list(POLICIES)),
    world=st.sampled_from(["empty", "maze"]),
    dynamics=st.sampled_from(["quadrotor", "double_integrator"]),
    dense=st.booleans(),
)
def test_attack_hypothesis(seed, n, policy, world, dynamics, dense):
    area = 5.0 if (dense and n <= 64) else None
    env = make_env(n, world=world, dynamics=dynamics, max_steps=60, area_size=area)
    run_attack(env, policy, seed, label=f" area={area}")


@pytest.mark.slow
@pytest.mark.parametrize("world", ["empty", "maze"])
def test_attack_1024_agents(world):
    env = make_env(1024, world=world, max_steps=150)
    t0 = time.perf_counter()
    s = run_attack(env, "goal_greedy", seed=11)
    _report(s, f"N=1024 {world} goal_greedy ({time.perf_counter() - t0:.1f} s)")


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["random", "chaser", "max_input"])
def test_attack_long_episodes(policy):
    """1000-step episodes (rare events accumulate): 64 agents in a 6 m maze."""
    env = make_env(64, world="maze", max_steps=1000, area_size=6.0)
    s = run_attack(env, policy, seed=13)
    _report(s, f"long {policy}")


# --------------------------------------------------------------------------- unfiltered baseline
def _unfiltered_violations(policy_cls, n=64, area=5.0, steps=150, seed=0):
    env = maicbf_env.parallel_env(n_agents=n, world="empty", max_steps=steps, area_size=area)
    obs0, _ = env.reset(seed=seed)
    pol = policy_cls(env, scale=3.0)
    o = np.stack([obs0[a] for a in env.possible_agents])
    r = env.swarm.config.agent_radius
    coll = inp = true_coll = 0
    for _ in range(steps):
        res = env.step_array(pol(o))
        o = res.obs
        coll += int(res.info["collision_agent"].sum() + res.info["collision_wall"].sum())
        inp += int(res.info["input_violation"].sum())
        pos = env.swarm.positions
        true_coll += len(cKDTree(pos).query_pairs(2 * r))
    return coll, inp, true_coll


@pytest.mark.parametrize("policy_cls", [GoalGreedyPolicy, ChaserPolicy])
def test_unfiltered_policies_are_unsafe(policy_cls):
    """Without the wrapper the same attacks do collide and leave the limits, so the checks above
    can see unsafety (and the monitor flags the same runs)."""
    coll, inp, true_coll = _unfiltered_violations(policy_cls)
    print(
        f"\nunfiltered {policy_cls.__name__}: {coll} collision flags, {true_coll} colliding pairs, "
        f"{inp} input violations"
    )
    assert coll > 0 and true_coll > 0
    assert inp > 0


def test_monitor_detects_unfiltered_collision():
    env = ICBFSafetyWrapper(
        maicbf_env.parallel_env(n_agents=64, world="empty", max_steps=150, area_size=5.0), mode="off"
    )
    with pytest.raises(AssertionError, match="beyond the limits|< 2r|from a wall|info"):
        run_attack(env, "chaser", seed=0)


# --------------------------------------------------------------------------- outside the assumptions
def _line_starts(n, area, z=1.0, spacing=0.8):
    xs = area / 2 + spacing * (np.arange(n) - (n - 1) / 2)
    starts = np.stack([xs, np.full(n, area / 2), np.full(n, z)], 1)
    goals = starts + np.array([0.0, 1.5, 0.0])
    return starts, goals


def test_velocity_outside_envelope_is_flagged():
    env = make_env(4, world="empty", max_steps=50)
    starts, goals = _line_starts(4, env.swarm.config.area_size)
    obs0, _ = env.reset(seed=0, options={"starts": starts, "goals": goals})
    sw = env.swarm
    sw.state[0, sw.model.vel_idx[0]] = 0.5  # |v| = 0.5 m/s > the 0.2 m/s envelope
    o = np.stack([obs0[a] for a in env.possible_agents])  # proposals from the observation at rest
    res = env.step_array(GoalGreedyPolicy(env, scale=3.0)(o))
    flag = np.asarray(res.info["filter_assumption_violated"])
    assert flag[0] and not flag[1:].any()
    assert res.info["filter_backup"][0]  # it brakes as hard as the limits allow
    assert not res.info["input_violation"].any()  # and still within the limits
    assert env.filter_counters["assumption_violated"] >= 1


def test_agents_too_close_are_flagged_dict_api():
    env = make_env(4, world="empty", max_steps=50)
    starts, goals = _line_starts(4, env.swarm.config.area_size)
    obs, _ = env.reset(seed=0, options={"starts": starts, "goals": goals})
    sw = env.swarm
    sw.state[1, sw.model.pos_idx] = sw.state[0, sw.model.pos_idx] + np.array([0.15, 0.0, 0.0])
    _, _, _, _, infos = env.step(NominalPolicy(env)(obs))
    flags = [infos[a]["filter_assumption_violated"] for a in env.possible_agents]
    assert flags[0] and flags[1] and not flags[2] and not flags[3]
    assert infos["agent_0"]["collision_agent"]  # the core sees the overlap too


def test_agent_inside_wall_margin_is_flagged():
    env = make_env(3, world="empty", max_steps=50)
    starts, goals = _line_starts(3, env.swarm.config.area_size)
    env.reset(seed=0, options={"starts": starts, "goals": goals})
    sw = env.swarm
    sw.state[2, sw.model.pos_idx[0]] = 0.05  # 5 cm from the boundary wall
    sw.state[2, sw.model.pos_idx[1]] = sw.config.area_size / 2
    res = env.step_array(np.zeros((3, 3)))
    flag = np.asarray(res.info["filter_assumption_violated"])
    assert flag[2] and not flag[:2].any()


def test_short_sensing_radius_is_refused_or_warned():
    base = maicbf_env.parallel_env(n_agents=8, world="empty", sensing_radius=1.0)
    need = base.swarm.model.required_sensing_radius(base.swarm.config.agent_radius)
    assert 1.0 < need
    with pytest.raises(ValueError, match="sensing_radius 1.000"):  # when the wrapper is built
        ICBFSafetyWrapper(base)
    with pytest.warns(UserWarning, match="sensing_radius 1.000 m is below"):
        env = ICBFSafetyWrapper(
            maicbf_env.parallel_env(n_agents=8, world="empty", sensing_radius=1.0), allow_short_sensing=True
        )
    env.reset(seed=0)
    assert env.safety_filter.short_sensing
    # exactly the required radius is accepted silently
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=8, world="empty", sensing_radius=need))
        env.reset(seed=0)


# --------------------------------------------------------------------------- API and RL clients
@pytest.mark.parametrize("world", ["empty", "maze"])
def test_wrapper_passes_parallel_api_test(world):
    from pettingzoo.test import parallel_api_test

    parallel_api_test(make_env(8, world=world, max_steps=60), num_cycles=30)


def test_sb3_ppo_through_supersuit_and_wrapper():
    ss = pytest.importorskip("supersuit")
    sb3 = pytest.importorskip("stable_baselines3")
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    env = make_env(4, world="empty", max_steps=50)
    vec = ss.pettingzoo_env_to_vec_env_v1(env)
    vec = ss.concat_vec_envs_v1(vec, 1, num_cpus=0, base_class="stable_baselines3")
    model = sb3.PPO("MlpPolicy", vec, n_steps=32, batch_size=64, n_epochs=1, device="cpu", verbose=0)
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(256)
    assert model.num_timesteps >= 256
    assert any(not torch.equal(a, b) for a, b in zip(before, model.policy.parameters()))
    obs = vec.reset()
    for _ in range(30):
        actions, _ = model.predict(obs, deterministic=False)
        obs, rew, dones, infos = vec.step(actions)
        for info in infos:
            assert not info["collision_agent"] and not info["collision_wall"] and not info["input_violation"]
            assert not info["filter_assumption_violated"]
    vec.close()


# --------------------------------------------------------------------------- configuration
def test_filter_config_validation():
    with pytest.raises(ValueError, match="mode"):
        FilterConfig(mode="mpc")
    with pytest.raises(ValueError, match="input_mode"):
        FilterConfig(input_mode="clip")
    with pytest.raises(ValueError, match="not available"):
        FilterConfig(qp_solver="no_such_solver")
    with pytest.raises(ValueError, match="not available"):
        FilterConfig(fallback_qp_solver="no_such_solver")
    with pytest.raises(ValueError, match="icbf_alpha"):
        FilterConfig(icbf_alpha=0.0)
    with pytest.raises(ValueError, match="beta"):
        FilterConfig(beta=0.0)
    base = maicbf_env.parallel_env(n_agents=4, world="empty")
    with pytest.raises(ValueError):
        ICBFSafetyWrapper(base, mode="bogus")
    with pytest.raises(ValueError, match="either"):
        ICBFSafetyWrapper(base, config=FilterConfig(), mode="off")


def test_mode_off_passes_actions_through():
    env = make_env(8, world="maze", max_steps=20, mode="off")
    obs0, _ = env.reset(seed=0)
    sw = env.swarm
    pol = RandomPolicy(env, scale=3.0, seed=1)
    Bpinv = np.linalg.pinv(sw.model.B)
    o = np.stack([obs0[a] for a in env.possible_agents])
    for _ in range(20):
        a = pol(o)
        safe, rep = env.filter_actions(a)
        np.testing.assert_array_equal(safe, a)
        assert not rep["modified"].any()
        x_prev = sw.state.copy()
        res = env.step_array(a)
        o = res.obs
        u = (sw.state - x_prev @ sw.model.A.T) @ Bpinv.T
        np.testing.assert_allclose(u, a, atol=1e-9)
    assert res.info["input_violation"].any()  # 3x the limits went through


def test_input_mode_icbf_keeps_limits_and_separation():
    env = make_env(32, world="maze", max_steps=100, area_size=5.0, input_mode="icbf")
    s = run_attack(env, "max_input", seed=21)
    _report(s, "input_mode=icbf max_input")


def test_nn_mpc_mode_attack():
    env = make_env(32, world="maze", max_steps=100, area_size=5.0, mode="nn+mpc")
    s = run_attack(env, "chaser", seed=5)
    _report(s, "nn+mpc chaser")
    assert s["exact_qp"] > 0


def test_filter_standalone_on_the_wrapper_states_matches_wrapper():
    """A SafetyFilter built like the wrapper builds one gives the wrapper's commands."""
    env = make_env(16, world="maze", max_steps=30, area_size=5.0)
    obs0, _ = env.reset(seed=2)
    sw, c = env.swarm, env.swarm.config
    f = SafetyFilter(
        sw.model, sw.world, c.agent_radius, c.sensing_radius, FilterConfig(), reach_tolerance=c.reach_tolerance
    )
    f.reset(sw.world, sw.n)
    pol = ChaserPolicy(env, scale=3.0)
    o = np.stack([obs0[a] for a in env.possible_agents])
    for _ in range(30):
        a = pol(o)
        u_ref, _ = f.filter(sw.state, a, goals=sw.goals)
        u, _ = env.filter_actions(a)
        np.testing.assert_array_equal(u, u_ref)
        o = env._base.step_array(u).obs
