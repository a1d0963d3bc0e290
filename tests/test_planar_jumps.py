"""Exact planar clearance walls (`planar.RayClearanceWall`): jump times located against dense
sampling of the geometry, `J` continuous across a tangency, batched vs joint engine on planar
corridors, gradients vs central differences, and many starts vs a loop of single starts."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

import fxjax
from fxjax import planar
from fxjax.planar import _switches
from reference import path_central_differences

EX1 = fxjax.examples.example1()
BANKS = [planar.Polyline([[-2.0, -2.0], [22.0, -2.0]]),
         planar.Polyline([[-2.0, 2.0], [22.0, 2.0]])]
ROCK = planar.Disc([10.0, 0.8], 0.5)
LEDGE = planar.Polygon([[14.0, -2.0], [17.0, -2.0], [15.5, -1.2]])
OBSTACLES = BANKS + [ROCK, LEDGE]
STRAIGHT = jnp.stack([jnp.linspace(0.0, 20.0, 6), jnp.zeros(6)], -1)
N = 48  # path samples: small, the walls are exact between them


def test_jump_times_match_the_geometry():
    # Straight path along y = 0 at U = 0.5: the left ray meets the disc (centre x = 10,
    # r = 0.5) for |x - 10| < 0.5, the right ray the ledge's slanted edges for 14 < x < 17.
    path = planar.BSplinePath(STRAIGHT, 0.5)
    corridor = planar.corridor_from_path(path, OBSTACLES, num_samples=N)
    up = np.sort(np.asarray(corridor.upper.breaks))
    lo = np.sort(np.asarray(corridor.lower.breaks))
    T = float(corridor.t_off_upper)
    # Arrival: 40 s (collinear control points: L = 20); the Gauss-Legendre arclength meets
    # the spline's knots inside sample intervals (|p'| kinks there): measured 1.8e-8 relative.
    np.testing.assert_allclose(T, 40.0, rtol=1e-7)
    # Located to solver precision in the path's own time map, whose error is that of the
    # arclength (≤ 1e-6 s here).
    np.testing.assert_allclose(up[:2], [2 * 9.5, 2 * 10.5], atol=2e-6)
    np.testing.assert_allclose(lo[:3], [28.0, 31.0, 34.0], atol=2e-6)
    assert np.all(up[2:] == T) and np.all(lo[3:] == T)  # unused slots parked at arrival
    # Values: exact geometry between the jumps, a jump at each.
    assert float(corridor.upper.left_limit(19.0)) == 2.0
    np.testing.assert_allclose(corridor.upper(20.0), 0.3, atol=1e-9)  # 0.8 - 0.5
    # (slope 0.27 m/s times the time-map error: measured 1.9e-7)
    np.testing.assert_allclose(corridor.lower(31.5), -1.2 - 0.8 * 0.25 / 1.5, atol=1e-6)


def test_the_two_walls_evaluated_together_equal_each_wall_on_its_own():
    # `Corridor.walls_at` / `walls_around` evaluate a path's two RayClearanceWalls from one
    # frame of the path, each wall one primitive, both sides of a jump together: the
    # numbers must be those of each wall's own `value_and_velocity`, to rounding (the same
    # arithmetic, vectorised differently). At the rock's tangency the wall's velocity is
    # ~60 m/s, the steep end of the smoothed `sqrt`, which amplifies rounding ~1e3-fold:
    # measured 1.2e-12 relative there, hence rtol 1e-10.
    path = planar.BSplinePath(STRAIGHT, 0.5)
    corridor = planar.corridor_from_path(path, OBSTACLES, num_samples=N)
    assert type(corridor.lower).evaluate_as_pair
    jumps = jnp.concatenate([corridor.lower.breaks[:3], corridor.upper.breaks[:2]])
    ts = jnp.concatenate([jnp.array([1.0, 20.0, 31.5]), jumps])
    for t in np.asarray(ts):
        left, right = corridor.walls_around(t)
        for side, state in (("left", left), ("right", right)):
            np.testing.assert_allclose(jax.tree.leaves(state),
                                       jax.tree.leaves(corridor.walls_at(t, side)),
                                       rtol=1e-10, atol=1e-15)
            d_l, v_l = corridor.lower.value_and_velocity(t, side)
            d_u, v_u = corridor.upper.value_and_velocity(t, side)
            np.testing.assert_allclose([state.lower, state.lower_velocity, state.upper,
                                        state.upper_velocity], [d_l, v_l, d_u, v_u],
                                       rtol=1e-10, atol=1e-15)
    # One site for either side (the quadrature engine's: a traced side per time) gives the
    # same numbers as each side's own evaluation.
    for left in (True, False):
        either = jax.vmap(corridor.walls_at_either_side)(ts, jnp.full(ts.shape, left))
        own = jax.vmap(lambda t: corridor.walls_at(t, "left" if left else "right"))(ts)
        np.testing.assert_allclose(jax.tree.leaves(either), jax.tree.leaves(own),
                                   rtol=1e-10, atol=1e-15)
    # The two walls share the path's frame (one evaluation for both), not the generic pair.
    for side in ("right", jnp.asarray(True)):
        assert type(corridor.lower).pair_value_and_velocity(
            corridor.lower, corridor.upper, 1.0, side) is not None
    # At a jump the two sides differ: at 34 s the right ray leaves the ledge's slanted edge
    # (falling at 0.8 / 1.5 * U = 0.27 m/s) for the bank; the distance is -2 on both sides
    # (the edge meets the bank there), the velocity is not.
    left, right = corridor.walls_around(corridor.lower.breaks[2])
    np.testing.assert_allclose([left.lower_velocity, right.lower_velocity],
                               [-0.8 / 1.5 * 0.5, 0.0], atol=1e-6)


def test_jump_times_on_a_curved_path_match_dense_sampling():
    cp = jnp.array([[0.0, 0.0], [4.0, 0.6], [8.0, -0.5], [12.0, 0.4], [16.0, -0.3],
                    [20.0, 0.0]])
    path = planar.BSplinePath(cp, 1.0)
    corridor = planar.corridor_from_path(path, OBSTACLES, num_samples=N)
    # Dense reference: the first primitive hit at 40001 samples of the same geometry.
    lower, upper = corridor.lower, corridor.upper
    geometry = upper.geometry
    ts = jnp.linspace(0.0, float(corridor.t_off_upper), 40001)
    for wall, sign in ((lower, -1.0), (upper, 1.0)):
        hits = jax.vmap(lambda t: jnp.argmin(geometry.ray(t, sign)[0]))(ts)
        dense = np.asarray(ts[1:][np.asarray(hits[1:] != hits[:-1])])
        found = np.sort(np.asarray(wall.breaks))[:len(dense)]
        assert len(dense) >= 1
        np.testing.assert_allclose(found, dense, atol=float(ts[1] - ts[0]))


def _cost_fn(engine):
    kw = dict(rtol=1e-11, atol=1e-14, max_steps=20_000) if engine == "joint" else {}

    def cost(cp, U):
        return planar.path_risk_cost(planar.BSplinePath(cp, U), OBSTACLES, EX1.system,
                                     num_samples=N, engine=engine, **kw)
    return cost


@functools.cache
def _cost(engine):
    # planar.compiler_options(): half the compile time of a planar program, same run time.
    return jax.jit(_cost_fn(engine), compiler_options=planar.compiler_options())


def test_batched_engine_at_its_defaults_matches_the_joint_engine():
    # Straight route 0.3 from the rock: P_hit ~ 1e-2, with four disc/corner jumps.
    cp, U = STRAIGHT, jnp.asarray(0.5)
    p_batch = -jnp.expm1(-(_cost("batch")(cp, U) - jnp.log(40.0)))
    p_joint = -jnp.expm1(-(_cost("joint")(cp, U) - jnp.log(40.0)))
    assert float(p_joint) > 1e-3
    # Fixed panels split at the located jumps and graded at the disc tangencies: measured
    # 1e-10; 1e-6 is the contract.
    np.testing.assert_allclose(p_batch, p_joint, rtol=0, atol=1e-6)


def test_cost_is_continuous_across_a_tangency():
    # Moving the rock's side of the path: the number of samples whose ray meets the disc
    # changes, which made the interpolated walls (and J) jump; exact walls do not.
    cost = _cost("batch")
    ys = jnp.linspace(-0.02, 0.02, 9)
    values = np.array([float(cost(STRAIGHT.at[2:4, 1].add(y), 0.5)) for y in ys])
    second = np.abs(np.diff(values, 2))
    first = np.abs(np.diff(values))
    # Smooth: second differences a small fraction of first differences.
    assert np.max(second) < 0.05 * np.max(first)


def test_gradient_matches_central_differences_in_points_and_speed():
    cp = STRAIGHT.at[1:-1, 1].set(jnp.array([0.1, -0.1, 0.05, -0.05]))
    U = jnp.asarray(0.5)
    cost = _cost("batch")
    g_cp, g_u = jax.jit(jax.grad(_cost_fn("batch"), argnums=(0, 1)),
                        compiler_options=planar.compiler_options())(cp, U)
    # h = 1e-5: truncation ~h², roundoff ~1e-16/h: ~1e-10
    entries = [(1, 1), (2, 1), (3, 0), (4, 1)]
    fd_cp, fd_u = path_central_differences(cost, cp, U, entries, h=1e-5)
    np.testing.assert_allclose([g_cp[i] for i in entries], fd_cp, rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(g_u, fd_u, rtol=1e-5, atol=1e-8)


def test_many_starts_equal_a_loop_of_single_starts():
    starts = planar.diverse_starts([0.0, 0.0], [20.0, 0.0], OBSTACLES, num_starts=2,
                                   num_control=6, spread=0.3, speed=0.5, num_samples=N)
    kw = dict(steps=2, num_samples=N, learning_rate=0.05)
    many = planar.optimise_paths(starts, OBSTACLES, EX1.system, **kw)
    assert many.cost.shape == (2, 3) and many.best.control_points.shape == (6, 2)
    for i in range(2):
        one = planar.optimise_path(planar.BSplinePath(starts.control_points[i], 0.5),
                                   OBSTACLES, EX1.system, **kw)
        # One batched solve (shared Σ to the latest arrival) against one solve to its own
        # arrival: the same J up to the quadrature error (~1e-10).
        np.testing.assert_allclose(many.cost[i], one.cost, rtol=1e-7)
    b = int(many.best_start)
    assert float(many.cost[b, many.best_step[b]]) == float(jnp.min(many.cost))
    assert not bool(jnp.any(many.dropped))


def test_every_disc_edge_gets_its_tangent_ladder_however_the_bracket_rounds():
    # The notebook's channel: each wall's ray passes over one rock, so each wall has one
    # switch where the rock appears and one where it vanishes, each with a ladder of soft
    # panel ends (four for the path, shared out between the walls' `soft_breaks`).
    # At the bisection's bracket (2^-44 of a sample interval) the ray meets the
    # disc or not by rounding, so classifying the switch there made a vanishing rock pass
    # for a crossing at some speeds (the ladder dropped: J jumped by ~1e-5 relative and its
    # gradient in U was 3x off at U = 1.3). Classified at the samples, it cannot flicker.
    obstacles = [planar.Polyline([[-2.0, -2.0], [42.0, -2.0]]),
                 planar.Polyline([[-2.0, 2.0], [42.0, 2.0]]),
                 planar.Disc([14.0, 0.75], 0.6), planar.Disc([27.0, -0.75], 0.6),
                 planar.Polygon([[33.0, -2.0], [37.0, -2.0], [35.0, -1.3]])]
    cp = jnp.stack([jnp.linspace(0.0, 40.0, 8), jnp.zeros(8)], -1)
    cp = cp.at[1:-1, 1].add(jnp.array([0.3, -0.2, 0.25, -0.3, 0.1, 0.05]))

    @functools.partial(jax.jit, compiler_options=planar.compiler_options())
    def ladders_and_cost(U):
        path = planar.BSplinePath(cp, U)
        corridor = planar.corridor_from_path(path, obstacles, num_samples=192)
        T = corridor.t_off_upper
        count = [jnp.sum(w.soft_breaks < T) / (1 + _switches.TANGENT_LAYERS)
                 for w in (corridor.lower, corridor.upper)]
        cost = planar.path_risk_cost(path, obstacles, EX1.system, num_samples=192)
        return jnp.stack(count), cost

    speeds = np.linspace(1.2999, 1.3001, 9)  # two of these dropped a ladder before
    out = [ladders_and_cost(jnp.asarray(u)) for u in speeds]
    for counts, _ in out:
        assert float(jnp.sum(counts)) == 4.0
    values = np.array([float(c) for _, c in out])
    # Smooth in U: second differences at this spacing are ~h² J'' ~ 1e-9; the dropped
    # ladder made them ~3e-5.
    assert np.max(np.abs(np.diff(values, 2))) < 1e-7


def test_a_path_passing_a_disc_twice_raises_for_exact_walls():
    # Tangent ladders are allotted per path, two per disc (one pass: the edge appears and
    # vanishes on the side the disc is on). A U-turn round a disc passes it twice (and the
    # turn sweeps the left ray over it): more grazes than slots is refused with what to do,
    # and the interpolated walls take the path.
    cp = jnp.array([[0.0, -1.0], [6.0, -1.0], [12.0, -1.0], [15.0, 1.0], [12.0, 3.0],
                    [6.0, 3.0], [0.0, 3.0]])
    path = planar.BSplinePath(cp, 1.0)
    disc = planar.Disc([8.0, 1.0], 0.5)
    with np.testing.assert_raises_regex(ValueError, "more than two per disc"):
        planar.corridor_from_path(path, [disc], num_samples=128)
    corridor = planar.corridor_from_path(path, [disc], num_samples=128, walls="interpolated")
    # On the way out the left ray meets the disc abreast of it, at most 1.5 m away (the
    # spline rises a little from y = -1 towards the turn).
    assert 1.0 < float(corridor.upper(8.0)) <= 1.5


def _walls_raise(path, obstacles, max_jumps):
    try:
        planar.corridor_from_path(path, obstacles, num_samples=N, max_jumps=max_jumps)
    except ValueError as error:
        assert "max_jumps" in str(error) or "two per disc" in str(error), error
        return True
    return False


def test_walls_supported_agrees_with_the_concrete_check_on_random_paths():
    # The optimiser's solves check no values, so it asks `exact_walls_supported` (rays at the
    # samples only) whether a path's exact walls represent it. It must agree with what
    # `corridor_from_path` refuses concretely: the lower ray over the ledge switches three
    # times (bank -> edge -> edge -> bank), the upper ray twice over the rock, and the
    # U-turn round a disc grazes it more than twice.
    from fxjax.planar._ray_wall import exact_walls_supported

    supported = jax.jit(exact_walls_supported, static_argnums=(2, 3))
    rng = np.random.default_rng(3)
    seen = set()
    for _ in range(6):
        cp = STRAIGHT.at[1:-1, 1].add(jnp.asarray(rng.uniform(-0.5, 0.5, 4)))
        path = planar.BSplinePath(cp, 0.5)
        for max_jumps in (2, 3):
            ok = bool(supported(path, tuple(OBSTACLES), N, max_jumps))
            assert ok == (not _walls_raise(path, OBSTACLES, max_jumps))
            seen.add(ok)
    turn = planar.BSplinePath(jnp.array([[0.0, -1.0], [6.0, -1.0], [12.0, -1.0], [15.0, 1.0],
                                         [12.0, 3.0], [6.0, 3.0], [0.0, 3.0]]), 1.0)
    disc = (planar.Disc([8.0, 1.0], 0.5),)
    assert not bool(supported(turn, disc, N, 8)) and _walls_raise(turn, disc, 8)
    assert seen == {True, False}


def test_the_optimiser_refuses_starts_its_exact_walls_cannot_represent():
    # With `max_jumps=2` the lower wall's three switches over the ledge do not fit: a
    # descent from such a start would report the cost of wrong walls, so it is refused with
    # corridor_from_path's message (one start) or dropped (many starts).
    path = planar.BSplinePath(STRAIGHT, 0.5)
    kw = dict(steps=1, num_samples=N, max_jumps=2)
    with np.testing.assert_raises_regex(ValueError, "switches obstacle 3 times"):
        planar.optimise_path(path, OBSTACLES, EX1.system, **kw)
    starts = planar.BSplinePath(jnp.stack([STRAIGHT, STRAIGHT.at[2:4, 1].add(0.2)]), 0.5)
    with np.testing.assert_raises_regex(ValueError, "every start"):
        planar.optimise_paths(starts, OBSTACLES, EX1.system, **kw)
