"""Walls that jump (`PiecewiseWall`): the truncated-Gaussian jump law (paper, Remark 1, applied
at every jump), the same in the joint and the batched engine, honoured by Monte Carlo, and
differentiable in the jump times and the pieces."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

import fxjax

# A well-damped oscillator (ζ = 0.5, ω = 1), stationary Var y = 1, from rest.
SYSTEM = fxjax.LinearSystem(jnp.array([[0.0, 1.0], [-1.0, -1.0]]),
                            jnp.array([[0.0], [np.sqrt(2.0)]]), jnp.array([1.0, 0.0]))
TIGHT = dict(engine="joint", rtol=1e-10, atol=1e-13)
T_JUMP = 8.0


def stepping(before, after, t_jump=T_JUMP):
    """A symmetric corridor `±before` that becomes `±after` at `t_jump`."""
    return fxjax.Corridor(fxjax.PiecewiseWall(t_jump, [-before, -after]),
                          fxjax.PiecewiseWall(t_jump, [before, after]))


def n_inside(lower, upper, var):
    s = np.sqrt(var)
    return scipy.stats.norm.cdf(upper / s) - scipy.stats.norm.cdf(lower / s)


def test_piecewise_wall_values_left_limits_and_velocities():
    wall = fxjax.PiecewiseWall([2.0, 5.0], [1.0, fxjax.SinusoidWall(0.5, 0.1, 4.0), jnp.inf])
    assert float(wall(1.9)) == 1.0 and float(wall(2.0)) == pytest.approx(0.5)
    assert float(wall.left_limit(2.0)) == 1.0  # right-continuous: the old piece just before
    assert float(wall(5.0)) == np.inf
    d, v = wall.value_and_velocity(3.0)
    assert float(v) == pytest.approx(0.1 * 2 * np.pi / 4.0 * np.cos(2 * np.pi * 3.0 / 4.0))
    d, v = wall.value_and_velocity(6.0)
    assert float(v) == 0.0  # no wall: no velocity
    np.testing.assert_array_equal(wall.jump_times(), [2.0, 5.0])


def test_walls_at_either_side_selects_the_side_per_time():
    # A traced side per time (one evaluation site for a time grid seen from both sides):
    # at a jump, at switch-on and at removal the left and right states differ, and each is
    # that of `walls_at` from its side.
    corridor = fxjax.Corridor(fxjax.PiecewiseWall(2.0, [-1.0, -0.5]),
                              fxjax.SinusoidWall(1.0, 0.2, 3.0), t_on=1.0, t_off_upper=4.0)
    ts = jnp.array([0.5, 1.0, 2.0, 3.0, 4.0, 2.0, 1.0, 4.0])
    left = jnp.array([True, True, True, True, True, False, False, False])
    either = jax.vmap(corridor.walls_at_either_side)(ts, left)
    for i, t in enumerate(np.asarray(ts)):
        own = corridor.walls_at(t, "left" if bool(left[i]) else "right")
        np.testing.assert_array_equal([x[i] for x in jax.tree.leaves(either)],
                                      jax.tree.leaves(own))
    assert float(either.lower[2]) == -1.0 and float(either.lower[5]) == -0.5  # the jump
    assert float(either.lower[1]) == -np.inf and float(either.lower[6]) == -1.0  # switch-on
    assert np.isfinite(float(either.upper[4])) and float(either.upper[7]) == np.inf  # removal


@pytest.mark.parametrize("before, after", [(3.0, 1.5), (1.5, 3.0)])
def test_jump_multiplies_survival_by_the_truncated_gaussian_factor(before, after):
    # Reported just before and at the jump: the hazard over 1e-9 s is negligible (~1e-10).
    ts = jnp.array([T_JUMP - 1e-9, T_JUMP])
    sol = fxjax.first_excursion(SYSTEM, stepping(before, after), 0.0, 10.0, ts=ts, **TIGHT)
    var = float(sol.cov_y[1])
    inner = min(before, after)
    expected = n_inside(-inner, inner, var) / n_inside(-before, before, var)
    ratio = float(jnp.exp(sol.log_reliability[1] - sol.log_reliability[0]))
    np.testing.assert_allclose(ratio, expected, rtol=1e-8)
    if after > before:
        assert ratio == pytest.approx(1.0, abs=1e-8)  # an outward jump loses nothing


def test_switch_on_removal_and_jumps_compose():
    # Switched on at 2, lower wall steps out at 5, upper wall steps in at 6, all removed at 9:
    # P_hit is frozen from 9 on and every jump is a factor.
    corridor = fxjax.Corridor(fxjax.PiecewiseWall(5.0, [-1.5, -2.5]),
                              fxjax.PiecewiseWall(6.0, [2.5, 1.2]), t_on=2.0, t_off=9.0)
    ts = jnp.array([1.0, 2.0, 8.9, 9.0, 12.0])
    sol = fxjax.first_excursion(SYSTEM, corridor, 0.0, 12.0, ts=ts, **TIGHT)
    assert float(sol.p_hit[0]) == 0.0
    var_on = float(sol.cov_y[1])
    np.testing.assert_allclose(sol.p_hit[1], 1 - n_inside(-1.5, 2.5, var_on), rtol=1e-9)
    np.testing.assert_allclose(sol.p_hit[4], sol.p_hit[3], rtol=0, atol=1e-15)
    assert float(sol.p_hit[3]) > float(sol.p_hit[2])


def test_jump_beyond_the_horizon_never_counts():
    sol = fxjax.first_excursion(SYSTEM, stepping(2.0, 1.0, t_jump=12.0), 0.0, 10.0,
                                ts=jnp.array([10.0]), **TIGHT)
    ref = fxjax.first_excursion(SYSTEM, fxjax.Corridor(-2.0, 2.0), 0.0, 10.0,
                                ts=jnp.array([10.0]), **TIGHT)
    np.testing.assert_allclose(sol.p_hit, ref.p_hit, rtol=1e-12)


# ---------------------------------------------------------------- joint vs batched engines


def candidate(p):
    """Per-candidate jump time `p[0]` (traced), inner half-width `p[1]`, a fixed jump at 3 of
    the lower wall to a sinusoid, and a switch-on at 1."""
    lower = fxjax.PiecewiseWall(3.0, [-2.0, fxjax.SinusoidWall(-1.7, 0.2, 5.0)])
    upper = fxjax.PiecewiseWall(p[0], [2.2, p[1]])
    return fxjax.Corridor(lower, upper, t_on=1.0)


PARAMS = jnp.array([[4.0, 1.4], [6.5, 1.8], [9.0, 1.1]])
TS = jnp.linspace(0.0, 10.0, 6)


@functools.cache
def batched(num_panels):
    return jax.jit(lambda p: fxjax.first_excursion_batch(
        SYSTEM, candidate, p, 0.0, 10.0, ts=TS, num_panels=num_panels).log_reliability)


@functools.cache
def joint():
    return jax.jit(jax.vmap(lambda p: fxjax.first_excursion(
        SYSTEM, candidate(p), 0.0, 10.0, ts=TS, **TIGHT).log_reliability))


def test_batched_engine_applies_the_same_jump_law_as_the_joint_engine():
    np.testing.assert_allclose(-jnp.expm1(batched(32)(PARAMS)), -jnp.expm1(joint()(PARAMS)),
                               rtol=0, atol=1e-8)


@pytest.mark.parametrize("engine", ["joint", "batch"])
def test_gradient_in_jump_time_and_piece_matches_central_difference(engine):
    solve = joint() if engine == "joint" else batched(32)

    def total(p):
        return jnp.sum(solve(p)[:, -1])

    grad = jax.grad(total)(PARAMS)
    h = 1e-5
    for i, j in [(0, 0), (1, 0), (1, 1), (2, 1)]:
        e = jnp.zeros_like(PARAMS).at[i, j].set(h)
        fd = (total(PARAMS + e) - total(PARAMS - e)) / (2 * h)
        np.testing.assert_allclose(grad[i, j], fd, rtol=1e-5, atol=1e-9)
        assert abs(float(fd)) > 1e-6  # every one of these moves P_hit


# ---------------------------------------------------------------- against Monte Carlo


@pytest.mark.slow
@pytest.mark.parametrize("before, after", [(2.4, 1.6), (1.8, 2.8)])
def test_monte_carlo_honours_jumps_and_agrees_with_the_ode(before, after):
    corridor = stepping(before, after)
    ts = jnp.array([T_JUMP - 0.05, T_JUMP, 14.0])
    ode = fxjax.first_excursion(SYSTEM, corridor, 0.0, 14.0, ts=ts, method="rice")
    mc = fxjax.monte_carlo(SYSTEM, corridor, 0.0, 14.0, ts=ts, num_paths=40_000,
                           key=jax.random.key(1))
    # Equal up to 4 standard errors plus the model error of Eq. (1) (the truncated-Gaussian
    # survivors; ~1e-3 on the paper's examples, see the README), which the jump law shares.
    tol = 4 * np.asarray(mc.stderr) + 5e-3
    np.testing.assert_array_less(np.abs(np.asarray(mc.p_hit - ode.p_hit)), tol)
    # What leaves over [t_j - 0.05, t_j]: the outer band at an inward jump (> 5 %), only the
    # continuous hazard over 0.05 s at an outward one (~0.2 %).
    jump_mc = float(mc.p_hit[1] - mc.p_hit[0])
    jump_ode = float(ode.p_hit[1] - ode.p_hit[0])
    se = np.sqrt(jump_mc * (1 - jump_mc) / mc.num_paths)
    if after > before:
        assert abs(jump_mc - jump_ode) < 4 * se + 1e-3 and jump_ode < 5e-3
    else:
        # The model error of the jump law: true survivors are depleted next to the old walls
        # (the density vanishes at an absorbing wall), the truncated Gaussian is not, so the
        # law over-estimates the loss in the outer band -- conservatively. Measured here:
        # 0.0853 (ODE) vs 0.0759 ± 0.0013 (MC), +12 % of the jump.
        assert jump_mc > 0.05
        assert jump_mc - 4 * se < jump_ode < 1.2 * jump_mc + 4 * se
