"""Tests for maicbf_env.dynamics: exact discretisation, structure, envelope, backup law, bounds."""

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from maicbf_env.dynamics import DoubleIntegratorModel, QuadrotorModel, make_model
from maicbf_env.metrics import input_violations

MODELS = [QuadrotorModel, DoubleIntegratorModel]


@pytest.fixture(scope="module", params=MODELS, ids=["quadrotor", "double_integrator"])
def model(request):
    return request.param()


# ---------------------------------------------------------------------------------- helpers
def nonpos_idx(model):
    return np.setdiff1d(np.arange(model.state_dim), model.pos_idx)


def from_envelope_coords(model, y, pos=None):
    """States x with E x = y on the non-position states (y (N, q)), positions ``pos`` (or 0)."""
    nonpos = nonpos_idx(model)
    Ered = model.envelope_matrix[:, nonpos]
    assert Ered.shape[0] == Ered.shape[1], "envelope must be square on the non-position states"
    x = np.zeros((y.shape[0], model.state_dim))
    x[:, nonpos] = np.linalg.solve(Ered, y.T).T
    if pos is not None:
        x[:, model.pos_idx] = pos
    return x


def sample_envelope(model, rng, n, shrink=1.0):
    q = len(model.envelope_bound)
    y = rng.uniform(-1.0, 1.0, (n, q)) * model.envelope_bound * shrink
    pos = rng.uniform(-5.0, 5.0, (n, model.pos_dim))
    x = from_envelope_coords(model, y, pos)
    assert np.all(model.in_envelope(x))
    return x


def envelope_corners(model):
    q = len(model.envelope_bound)
    corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * q, indexing="ij")).reshape(q, -1).T
    return from_envelope_coords(model, corners * model.envelope_bound)


def rk4_hold(model, x, u, dt, substeps):
    h = dt / substeps
    for _ in range(substeps):
        k1 = model.f(x, u)
        k2 = model.f(x + 0.5 * h * k1, u)
        k3 = model.f(x + 0.5 * h * k2, u)
        k4 = model.f(x + h * k3, u)
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


# ---------------------------------------------------------------------------------- discretisation
def test_step_matches_fine_rk4(model):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, model.state_dim))
    u = rng.normal(size=(200, model.input_dim)) * model.u_limit * 3
    ref = rk4_hold(model, x, u, model.dt, 200)
    got = model.step(x, u)
    assert got.shape == x.shape
    assert np.max(np.abs(got - ref)) < 1e-9


def test_step_matches_solve_ivp(model):
    from scipy.integrate import solve_ivp

    rng = np.random.default_rng(1)
    x = rng.normal(size=(5, model.state_dim))
    u = rng.normal(size=(5, model.input_dim))
    got = model.step(x, u)
    for i in range(5):
        sol = solve_ivp(
            lambda t, s: model.f(s[None], u[i : i + 1])[0],
            (0.0, model.dt),
            x[i],
            rtol=1e-11,
            atol=1e-13,
            method="DOP853",
        )
        assert np.max(np.abs(sol.y[:, -1] - got[i])) < 1e-9


def test_matrices_match_expm_reference(model):
    n, m = model.state_dim, model.input_dim
    M = np.zeros((n + m, n + m))
    M[:n, :n] = model.A_c
    M[:n, n:] = model.B_c
    E = scipy.linalg.expm(M * model.dt)
    np.testing.assert_allclose(model.A, E[:n, :n], atol=1e-13)
    np.testing.assert_allclose(model.B, E[:n, n:], atol=1e-13)
    # and the closed form (A_c is nilpotent: A_c^3 = 0 for both models)
    dt, Ac, Bc = model.dt, model.A_c, model.B_c
    assert np.allclose(np.linalg.matrix_power(Ac, 3), 0)
    np.testing.assert_allclose(model.A, np.eye(n) + Ac * dt + Ac @ Ac * dt**2 / 2, atol=1e-14)
    np.testing.assert_allclose(model.B, Bc * dt + Ac @ Bc * dt**2 / 2 + Ac @ Ac @ Bc * dt**3 / 6, atol=1e-14)


def test_step_is_batched_linear_map(model):
    rng = np.random.default_rng(2)
    x = rng.normal(size=(7, model.state_dim))
    u = rng.normal(size=(7, model.input_dim))
    np.testing.assert_allclose(model.step(x, u), x @ model.A.T + u @ model.B.T, atol=1e-14)
    np.testing.assert_allclose(model.step(x[3:4], u[3:4])[0], model.A @ x[3] + model.B @ u[3], atol=1e-14)


def test_quadrotor_structure():
    m = QuadrotorModel()
    assert (m.state_dim, m.input_dim, m.pos_dim) == (8, 3, 3)
    eye_x, eye_u = np.eye(8), np.eye(3)
    zx, zu = np.zeros((8, 8)), np.zeros((8, 3))
    fx = m.f(eye_x, zu)  # row i = f(e_i, 0)
    expected = np.zeros((8, 8))
    expected[3, 0] = expected[4, 1] = expected[5, 2] = 1.0  # p_dot = v
    expected[6, 3] = 1.0  # vx_dot = s6
    expected[7, 4] = 1.0  # vy_dot = s7
    np.testing.assert_array_equal(fx, expected)
    fu = m.f(np.zeros((3, 8)), eye_u)
    expected_u = np.zeros((3, 8))
    expected_u[2, 5] = 1.0  # vz_dot = u2
    expected_u[0, 6] = 1.0  # s6_dot = u0
    expected_u[1, 7] = 1.0  # s7_dot = u1
    np.testing.assert_array_equal(fu, expected_u)
    assert np.all(m.f(zx, zu) == 0)
    np.testing.assert_array_equal(m.pos_idx, [0, 1, 2])
    np.testing.assert_array_equal(m.vel_idx, [3, 4, 5])


def test_double_integrator_structure():
    m = DoubleIntegratorModel()
    assert (m.state_dim, m.input_dim, m.pos_dim) == (4, 2, 2)
    fx = m.f(np.eye(4), np.zeros((4, 2)))
    expected = np.zeros((4, 4))
    expected[2, 0] = expected[3, 1] = 1.0
    np.testing.assert_array_equal(fx, expected)
    fu = m.f(np.zeros((2, 4)), np.eye(2))
    np.testing.assert_array_equal(fu, [[0, 0, 1, 0], [0, 0, 0, 1]])


def test_default_limits():
    q = QuadrotorModel()
    np.testing.assert_allclose(q.u_limit, [np.deg2rad(12), np.deg2rad(12), 0.2], rtol=1e-15)
    assert q.v_max == pytest.approx(0.2)
    assert q.dt == pytest.approx(0.05)
    d = DoubleIntegratorModel()
    np.testing.assert_allclose(d.u_limit, [0.2, 0.2])
    assert d.v_max == pytest.approx(0.2)


def test_make_model():
    assert isinstance(make_model("quadrotor"), QuadrotorModel)
    assert isinstance(make_model("double_integrator", dt=0.1), DoubleIntegratorModel)
    assert make_model("double_integrator", dt=0.1).dt == 0.1
    with pytest.raises(ValueError, match="nope"):
        make_model("nope")


# ---------------------------------------------------------------------------------- envelope
def test_envelope_sampling_helper_is_sane(model):
    """The sampler hits the envelope boundary (corners have value exactly 1) and outside points fail."""
    xs = envelope_corners(model)
    np.testing.assert_allclose(model.envelope_values(xs), 1.0, atol=1e-12)
    out = from_envelope_coords(model, np.tile(1.01 * model.envelope_bound, (1, 1)))
    assert not model.in_envelope(out)[0]


def test_envelope_invariant_under_backup(model):
    rng = np.random.default_rng(3)
    x = np.concatenate([sample_envelope(model, rng, 400), envelope_corners(model)])
    for _ in range(500):
        u = model.backup(x)
        assert np.all(np.abs(u) <= model.u_limit * (1 + 1e-9)), "backup input left the limits"
        assert not np.any(input_violations(u, model.u_limit))
        x = model.step(x, u)
        assert np.all(model.in_envelope(x)), "backup left the envelope"


def test_backup_brings_speed_to_rest(model):
    rng = np.random.default_rng(4)
    x = np.concatenate([sample_envelope(model, rng, 200), envelope_corners(model)])
    for _ in range(600):
        x = model.step(x, model.backup(x))
    speed = np.linalg.norm(model.velocity(x), axis=1)
    assert speed.max() < 1e-3
    # everything else (tilt) settles too
    assert np.abs(x[:, nonpos_idx(model)]).max() < 1e-3


_MODEL_CACHE: dict = {}


@pytest.mark.parametrize("cls", MODELS, ids=["quadrotor", "double_integrator"])
@settings(max_examples=15, deadline=None, database=None)
@given(y=arrays(np.float64, 5, elements=st.floats(-1.0, 1.0)))
def test_envelope_invariance_hypothesis(cls, y):
    model = _MODEL_CACHE.setdefault(cls, cls())
    q = len(model.envelope_bound)
    x = from_envelope_coords(model, (y[:q] * model.envelope_bound)[None])
    for _ in range(500):
        u = model.backup(x)
        assert not input_violations(u, model.u_limit)[0]
        x = model.step(x, u)
        assert model.in_envelope(x)[0]


def test_envelope_input_box_contains_backup_and_is_safe(model):
    rng = np.random.default_rng(5)
    x = np.concatenate([sample_envelope(model, rng, 300), envelope_corners(model)])
    lo, hi = model.envelope_input_box(x)
    assert lo.shape == hi.shape == (len(x), model.input_dim)
    ub = model.backup(x)
    tol = 1e-12
    assert np.all(lo <= ub + tol) and np.all(ub <= hi + tol), "box misses the backup input"
    assert np.all(lo >= -model.u_limit - tol) and np.all(hi <= model.u_limit + tol)
    for _ in range(20):
        u = lo + rng.uniform(0.0, 1.0, lo.shape) * (hi - lo)
        nxt = model.step(x, u)
        assert np.all(model.in_envelope(nxt, tol=1e-9))
        assert not np.any(input_violations(u, model.u_limit))
    # the vertices of the box too
    for sel in range(2**model.input_dim):
        bits = np.array([(sel >> k) & 1 for k in range(model.input_dim)], bool)
        u = np.where(bits, hi, lo)
        assert np.all(model.in_envelope(model.step(x, u), tol=1e-9))


def test_envelope_input_box_is_tight(model):
    """Slightly beyond a box edge that comes from the envelope (not the limit) leaves the envelope."""
    rng = np.random.default_rng(6)
    x = np.concatenate([sample_envelope(model, rng, 300), envelope_corners(model)])
    lo, hi = model.envelope_input_box(x)
    eps = 1e-4
    checked = 0
    for k in range(model.input_dim):
        for edge, sign, inner in (
            (hi, 1.0, hi[:, k] < model.u_limit[k] - 1e-6),
            (lo, -1.0, lo[:, k] > -model.u_limit[k] + 1e-6),
        ):
            if not inner.any():
                continue
            u = np.clip(model.backup(x[inner]), lo[inner], hi[inner])
            u[:, k] = edge[inner, k] + sign * eps
            assert not np.any(model.in_envelope(model.step(x[inner], u), tol=0.0))
            checked += int(inner.sum())
    assert checked >= 10, "no envelope-limited box edges sampled"


# ---------------------------------------------------------------------------------- motion bounds
def _max_displacement_rollout(model, x, u0, steps):
    """Apply u0 for one step then the backup; per-run max distance from the start position, and
    per-axis max |dp|."""
    p0 = model.position(x).copy()
    x = model.step(x, u0)
    dmax = np.linalg.norm(model.position(x) - p0, axis=1)
    axis_max = np.abs(model.position(x) - p0)
    for _ in range(steps - 1):
        x = model.step(x, model.backup(x))
        dp = model.position(x) - p0
        dmax = np.maximum(dmax, np.linalg.norm(dp, axis=1))
        axis_max = np.maximum(axis_max, np.abs(dp))
    return dmax, axis_max, x


def test_displacement_bound_holds(model):
    rng = np.random.default_rng(7)
    x = np.concatenate([sample_envelope(model, rng, 300), envelope_corners(model)])
    n = len(x)
    du_max = rng.uniform(0.0, 1.0, (n, model.input_dim)) * model.u_limit
    du_max[:20] = 0.0  # pure backup rows
    bound = model.displacement_bound(x, du_max)
    assert bound.shape == (n,)
    for trial in range(3):
        # extreme deviations (+-du_max) maximise the displacement in the linear map
        sign = rng.choice([-1.0, 1.0], du_max.shape) if trial else np.ones_like(du_max)
        u = model.backup(x) + sign * du_max
        dmax, _, xf = _max_displacement_rollout(model, x, u, 2000)
        assert np.all(dmax <= bound + 1e-9), f"bound violated by {np.max(dmax - bound)}"
        assert np.abs(model.velocity(xf)).max() < 1e-9  # the rollout really ended at rest
    # the bound is not vacuous: within a factor of a few of what is observed
    assert np.median(bound / np.maximum(dmax, 1e-9)) < 3.0


def _stop_distance(model):
    """Per-axis and overall bound on the backup's stopping displacement from the envelope."""
    axis = model.disp_env_gain @ model.envelope_bound
    return axis, float(np.linalg.norm(axis))


def test_stop_distance_bounds_corner_rollouts(model):
    stop_axis, stop = _stop_distance(model)
    x = envelope_corners(model)
    u0 = model.backup(x)
    dmax, axis_max, _ = _max_displacement_rollout(model, x, u0, 2000)
    assert dmax.max() <= stop + 1e-9
    assert np.all(axis_max.max(axis=0) <= stop_axis + 1e-9)
    # with du = 0 the displacement bound at the corners is exactly the stopping distance
    b = model.displacement_bound(x, np.zeros((len(x), model.input_dim)))
    np.testing.assert_allclose(b, stop, rtol=1e-12)
    # per-axis sup is attained by some corner (tight to 1%)
    assert np.all(axis_max.max(axis=0) >= 0.99 * stop_axis)


def test_max_step_motion_bounds_one_step(model):
    rng = np.random.default_rng(8)
    x = np.concatenate([sample_envelope(model, rng, 500), envelope_corners(model)])
    u = rng.choice([-1.0, 1.0], (len(x), model.input_dim)) * model.u_limit
    dp = np.linalg.norm(model.position(model.step(x, u)) - model.position(x), axis=1)
    assert dp.max() <= model.max_step_motion() + 1e-12
    assert model.max_step_motion() > 0


def test_max_plan_displacement_is_a_bound(model):
    """Any command within the limits for one step, then the backup: never farther than max_plan_displacement."""
    rng = np.random.default_rng(10)
    x = np.concatenate([sample_envelope(model, rng, 300), envelope_corners(model)])
    D = model.max_plan_displacement()
    assert D >= _stop_distance(model)[1]
    for trial in range(3):
        if trial == 0:
            u = np.tile(model.u_limit, (len(x), 1))
        else:
            u = rng.choice([-1.0, 1.0], (len(x), model.input_dim)) * model.u_limit
        dmax, _, _ = _max_displacement_rollout(model, x, u, 2000)
        assert dmax.max() <= D + 1e-9
    # it is displacement_bound at the envelope corners with the widest deviation |u - u_b| <= 2 u_limit
    c = envelope_corners(model)
    b = model.displacement_bound(c, np.tile(2 * model.u_limit, (len(c), 1)))
    np.testing.assert_allclose(b, D, rtol=1e-12)


def test_required_sensing_radius_formula(model):
    for r in (0.1, 0.3):
        expected = 2 * model.max_plan_displacement() + 2 * r + 4 * model.max_step_motion()
        assert model.required_sensing_radius(r) == pytest.approx(expected, rel=1e-14)
        # at least what two braking agents need to close the gap before both have sensed each other
        assert model.required_sensing_radius(r) >= 2 * (_stop_distance(model)[1] + model.max_step_motion()) + 2 * r
