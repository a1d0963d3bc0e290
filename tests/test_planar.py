"""`fxjax.planar`: path geometry, lateral clearances against hand-computed geometry, the
corridor in the solvers, gradients of the risk cost, and bad geometry."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fxjax
from fxjax import planar
from reference import path_central_differences

EX1 = fxjax.examples.example1()
STRAIGHT = jnp.stack([jnp.linspace(0.0, 10.0, 5), jnp.zeros(5)], -1)
BANKS = (planar.Polyline([[-1.0, -2.0], [11.0, -2.0]]),
         planar.Polyline([[-1.0, 2.0], [4.0, 2.0], [11.0, 2.0]]))


def test_bspline_interpolates_ends_and_straight_length_is_exact():
    cp = jnp.array([[0.0, 0.0], [1.0, 2.0], [3.0, -1.0], [5.0, 1.0], [6.0, 0.5]])
    points, _, _ = planar.BSplinePath(cp, 2.0).sample(33)
    np.testing.assert_allclose(points[0], cp[0], atol=1e-14)
    np.testing.assert_allclose(points[-1], cp[-1], atol=1e-14)
    path = planar.BSplinePath(STRAIGHT, 2.0)
    # Collinear control points: the arclength is exactly 10 (trapezoid on a spline whose speed
    # |p'(u)| is piecewise quadratic: error O(h²) ~ 1e-4 at 512 samples, measured 8e-5).
    np.testing.assert_allclose(path.length(), 10.0, rtol=2e-5)
    np.testing.assert_allclose(path.duration(), 5.0, rtol=2e-5)


def test_bspline_tangent_matches_finite_difference_of_points():
    cp = jnp.array([[0.0, 0.0], [1.0, 2.0], [3.0, -1.0], [5.0, 1.0], [6.0, 0.5], [8.0, 0.0]])
    n = 2001
    points, tangents, s = planar.BSplinePath(cp, 1.0).sample(n)
    chord = points[2:] - points[:-2]
    fd = chord / jnp.linalg.norm(chord, axis=-1, keepdims=True)
    np.testing.assert_allclose(tangents[1:-1], fd, atol=1e-5)  # O(h²) with h = 5e-4
    # Arclength against the polyline of the fine samples.
    np.testing.assert_allclose(s[-1], jnp.sum(jnp.linalg.norm(jnp.diff(points, axis=0),
                                                                axis=-1)), rtol=1e-6)


def test_clearances_match_hand_geometry():
    disc = planar.Disc([5.0, 1.0], 0.5)
    square = planar.Polygon([[6.0, -1.5], [7.0, -1.5], [7.0, -0.5], [6.0, -0.5]])
    path = planar.BSplinePath(STRAIGHT, 1.0)
    points, s, d_lower, d_upper = planar.clearances(path, BANKS + (disc, square), 401)
    x = np.asarray(points[:, 0])
    np.testing.assert_allclose(points[:, 1], 0.0, atol=1e-14)
    # Upper: the bank at y = 2, or the disc's lower arc y = 1 - sqrt(r² - (x - 5)²).
    inside = np.abs(x - 5.0) < 0.5
    arc = 1.0 - np.sqrt(np.maximum(0.25 - (x - 5.0) ** 2, 0.0))
    np.testing.assert_allclose(d_upper, np.where(inside, arc, 2.0), atol=1e-12)
    # Lower: the bank at y = -2, or the square's top edge y = -0.5 for 6 <= x <= 7.
    over = (x >= 6.0) & (x <= 7.0)
    np.testing.assert_allclose(d_lower, np.where(over, -0.5, -2.0), atol=1e-12)


def test_no_obstacle_on_one_side_gives_an_infinite_wall():
    path = planar.BSplinePath(STRAIGHT, 1.0)
    _, _, d_lower, d_upper = planar.clearances(path, BANKS[1:], 65)
    assert np.all(np.isposinf(d_lower * -1))
    corridor = planar.corridor_from_path(path, BANKS[1:], num_samples=65)
    walls = corridor.walls_at(3.0)
    assert np.isneginf(walls.lower) and float(walls.upper) == pytest.approx(2.0)
    assert float(walls.lower_velocity) == 0.0


def test_slanted_path_clearance_to_a_disc():
    # Path along the diagonal y = x; a disc of radius 0.5 centred 1.5 to the left of the
    # point (3, 3): the left-normal ray from (3, 3) meets it at distance 1.0.
    cp = jnp.stack([jnp.linspace(0.0, 6.0, 4), jnp.linspace(0.0, 6.0, 4)], -1)
    normal = jnp.array([-1.0, 1.0]) / jnp.sqrt(2.0)
    disc = planar.Disc(jnp.array([3.0, 3.0]) + 1.5 * normal, 0.5)
    lam = disc.ray_distance(jnp.array([[3.0, 3.0]]), normal[None])
    np.testing.assert_allclose(lam, [1.0], atol=1e-14)
    points, s, d_lower, d_upper = planar.clearances(planar.BSplinePath(cp, 1.0), [disc], 201)
    i = int(jnp.argmin(jnp.abs(points[:, 0] - 3.0)))
    np.testing.assert_allclose(points[i], [3.0, 3.0], atol=1e-12)
    np.testing.assert_allclose(d_upper[i], 1.0, atol=1e-12)
    assert np.all(np.isneginf(d_lower))


def test_corridor_from_path_in_first_excursion_freezes_after_arrival():
    # Banks at ±2 around a straight 10 m path at U = 0.5: T = 20; P_hit is frozen after T.
    path = planar.BSplinePath(STRAIGHT, 0.5)
    corridor = planar.corridor_from_path(path, BANKS, num_samples=65)
    T = float(path.duration(65))
    assert float(corridor.t_off_upper) == pytest.approx(T)
    ts = jnp.array([0.5 * T, T, T + 5.0])
    sol = fxjax.first_excursion(EX1.system, corridor, 0.0, T + 5.0, ts=ts)
    ref = fxjax.first_excursion(EX1.system, fxjax.Corridor(-2.0, 2.0, t_off=T), 0.0, T + 5.0,
                                ts=ts)
    # Constant walls ±2 reproduced exactly by the interpolated clearance walls.
    # (At 0.5 T, log P_a ~ -5e-24 lies far below the solver's absolute tolerance: the exact
    # walls' parked jump slots at T change the step sequence, measured 7.6e-30 apart there.)
    np.testing.assert_allclose(sol.log_reliability, ref.log_reliability, rtol=1e-9, atol=1e-28)
    assert float(sol.log_reliability[2]) == float(sol.log_reliability[1])


# ---- the risk cost and its gradient ----------------------------------------------------------

# Banks with bends: continuous clearances (kinks at the vertices), so J is differentiable.
# (A disc or polygon corner makes the clearance jump where a ray slides off it; J then jumps
# by a small amount whenever a sample's ray crosses tangency, and finite differences straddling
# such an event are meaningless.)
BENT_BANKS = (planar.Polyline([[-1.0, -1.2], [5.0, -0.8], [11.0, -1.2]]),
              planar.Polyline([[-1.0, 1.0], [3.0, 1.1], [11.0, 0.9]]))
BENT = jnp.array([[0.0, 0.0], [2.5, -0.2], [5.0, -0.3], [7.5, -0.1], [10.0, 0.0]])


@functools.cache
def cost_fn(engine):
    def cost(cp, U):
        kw = dict(num_panels=64) if engine == "batch" else dict(rtol=1e-10, atol=1e-13)
        return planar.path_risk_cost(planar.BSplinePath(cp, U), BENT_BANKS, EX1.system,
                                     num_samples=64, engine=engine, **kw)
    # planar.compiler_options(): half the compile time of a planar program, same run time.
    opts = planar.compiler_options()
    return (jax.jit(cost, compiler_options=opts),
            jax.jit(jax.grad(cost, argnums=(0, 1)), compiler_options=opts))


def test_risk_cost_gradient_matches_central_difference():
    # d log J / d(control points, U) through the geometry, clearance walls and the batched
    # solve (fixed quadrature, so log J is a smooth deterministic function of the inputs).
    # Central differences with h = 1e-5: truncation ~1e-10, roundoff ~1e-16 / h ~ 1e-11.
    cost, grad = cost_fn("batch")
    U = jnp.asarray(0.4)
    g_cp, g_u = grad(BENT, U)
    assert np.all(np.isfinite(g_cp)) and np.isfinite(g_u)
    entries = [(1, 1), (2, 1), (2, 0), (3, 1)]
    fd_cp, fd_u = path_central_differences(cost, BENT, U, entries, h=1e-5)
    np.testing.assert_allclose([g_cp[i] for i in entries], fd_cp, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(g_u, fd_u, rtol=1e-5, atol=1e-9)


def test_joint_and_batched_risk_cost_gradients_agree():
    # The optimiser's default engine (adaptive joint solve, reverse mode through diffrax)
    # against the batched engine: both differentiate the same J; they differ by the batched
    # quadrature error (~1e-6 in P_hit here), so 1e-3 relative on the gradient.
    U = jnp.asarray(0.4)
    g_batch = cost_fn("batch")[1](BENT, U)
    g_joint = cost_fn("joint")[1](BENT, U)
    scale = float(jnp.max(jnp.abs(g_batch[0])))
    np.testing.assert_allclose(g_joint[0], g_batch[0], rtol=1e-3, atol=1e-3 * scale)
    np.testing.assert_allclose(g_joint[1], g_batch[1], rtol=1e-3)


def test_batched_planar_candidates_match_joint_solve():
    # Paths of different lengths: each candidate's corridor is removed at its own arrival time
    # (a per-candidate t_off), solved to the longest T. Banks only (one with a bend), so the
    # clearances are continuous: the fixed quadrature converges fast. (Where a ray jumps onto a
    # disc the wall is steep and the joint solve is the accurate engine; see path_risk_cost.)
    banks = BENT_BANKS

    def corridor_fn(p):
        cp = BENT.at[1:-1, 1].add(p[0] * jnp.array([1.0, 1.5, 1.0]))
        return planar.corridor_from_path(planar.BSplinePath(cp, p[1]), banks, num_samples=64)

    params = jnp.array([[0.0, 0.4], [0.3, 0.5]])
    T = max(float(corridor_fn(p).t_off_upper) for p in params)
    ts = jnp.array([0.5 * T, T])
    sol = fxjax.first_excursion_batch(EX1.system, corridor_fn, params, 0.0, T, ts=ts,
                                      num_panels=64)
    for i in range(2):
        ref = fxjax.first_excursion(EX1.system, corridor_fn(params[i]), 0.0, T, ts=ts,
                                    engine="joint", rtol=1e-11, atol=1e-14, max_steps=20_000)
        # C1 clearance walls with kinks in their second derivative at every knot: the
        # quadrature converges algebraically; 1e-6 (the default-settings contract).
        np.testing.assert_allclose(sol.p_hit[i], ref.p_hit, rtol=0, atol=1e-6)
        assert float(ref.p_hit[-1]) > 1e-5  # the walls matter (measured 4.8e-5 or more)


# ---- bad geometry ----------------------------------------------------------------------------


def test_self_intersecting_bank_is_rejected():
    with pytest.raises(ValueError, match="intersects itself"):
        planar.Polyline([[0.0, 0.0], [2.0, 2.0], [2.0, 0.0], [0.0, 2.0]])
    with pytest.raises(ValueError, match="intersects itself"):
        planar.Polygon([[0.0, 0.0], [2.0, 2.0], [2.0, 0.0], [0.0, 2.0]])


def test_path_starting_inside_an_obstacle_is_rejected():
    path = planar.BSplinePath(STRAIGHT, 1.0)
    with pytest.raises(ValueError, match="starts inside an obstacle"):
        planar.corridor_from_path(path, [planar.Disc([0.1, 0.0], 0.5)], num_samples=32)
    with pytest.raises(ValueError, match="starts inside an obstacle"):
        planar.corridor_from_path(
            path, [planar.Polygon([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])],
            num_samples=32)


def test_path_crossing_a_bank_is_rejected():
    cp = jnp.array([[0.0, 0.0], [3.0, 0.0], [6.0, 4.0], [10.0, 4.0]])
    with pytest.raises(ValueError, match="enters or crosses"):
        planar.corridor_from_path(planar.BSplinePath(cp, 1.0), BANKS, num_samples=64)


def test_path_checks_under_jit_raise_at_run_time():
    # Traced control points: the same conditions are checked inside the program (one
    # `eqx.branched_error_if`, on the walls' signs) and raise when the program runs.
    crossing = jnp.array([[0.0, 0.0], [3.0, 0.0], [6.0, 4.0], [10.0, 4.0]])
    straight = jnp.stack([jnp.linspace(0.0, 10.0, 4), jnp.zeros(4)], -1)
    rocks = [*BANKS, planar.Disc([3.0, 0.9], 0.3), planar.Disc([7.0, 0.9], 0.3)]

    @eqx.filter_jit
    def upper_wall(cp, obstacles, max_jumps):
        corridor = planar.corridor_from_path(planar.BSplinePath(cp, 1.0), obstacles,
                                             num_samples=32, max_jumps=max_jumps)
        return corridor.upper(1.0)

    # The upper ray switches five times: each rock appears and vanishes, and the bank
    # turns at its vertex x = 4.
    assert np.isfinite(float(upper_wall(straight, rocks, 5)))
    with pytest.raises(Exception, match="enters or crosses an obstacle"):
        upper_wall(crossing, BANKS, 5)
    with pytest.raises(Exception, match="more times than `max_jumps`"):
        upper_wall(straight, rocks, 4)


@pytest.mark.parametrize("U", [0.0, -1.0])
def test_non_positive_speed_is_rejected(U):
    with pytest.raises(ValueError, match="speed U must be positive"):
        planar.BSplinePath(STRAIGHT, U)


def test_bad_shapes_are_rejected():
    with pytest.raises(ValueError, match="at least 4 control points"):
        planar.BSplinePath(STRAIGHT[:3], 1.0)
    with pytest.raises(ValueError, match="positive radius"):
        planar.Disc([0.0, 0.0], 0.0)
    with pytest.raises(TypeError, match="BSplinePath"):
        planar.corridor_from_path(STRAIGHT, BANKS)
