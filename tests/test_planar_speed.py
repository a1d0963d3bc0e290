"""Speed as a decision: a plant whose disturbance grows with `U`
(`fxjax.examples.speed_dependent_plant`), `J(U)` with an interior optimum, its gradient in `U`
against central differences, and `optimise_path(..., optimise_speed=True)` moving `U` down
the slope of `J`."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fxjax
from fxjax import planar

BANKS = [planar.Polyline([[-2.0, -2.0], [22.0, -2.0]]),
         planar.Polyline([[-2.0, 2.0], [22.0, 2.0]])]
ROCK = planar.Disc([10.0, 0.8], 0.5)
OBSTACLES = BANKS + [ROCK]
CP = jnp.stack([jnp.linspace(0.0, 20.0, 6), jnp.array([0.0, 0.1, -0.1, 0.0, 0.05, 0.0])], -1)
N = 48


def test_speed_dependent_plant_is_example1_at_the_reference_speed_and_scales_its_noise():
    ex1 = fxjax.examples.example1().system
    at_ref = fxjax.examples.speed_dependent_plant(1.0)
    np.testing.assert_array_equal(at_ref.A(0.0), ex1.A(0.0))
    np.testing.assert_array_equal(at_ref.G(0.0), ex1.G(0.0))
    fast = fxjax.examples.speed_dependent_plant(jnp.asarray(2.5))
    np.testing.assert_allclose(fast.G(0.0), 2.5**2 * ex1.G(0.0), rtol=1e-15)
    with pytest.raises(ValueError, match="scalar"):
        fxjax.examples.speed_dependent_plant(jnp.ones(2))


@functools.cache
def _cost():
    def cost(u):
        path = planar.BSplinePath(CP, u)
        return planar.path_risk_cost(path, OBSTACLES, fxjax.examples.speed_dependent_plant,
                                     num_samples=N)
    return jax.jit(jax.value_and_grad(cost))


def test_cost_has_an_interior_optimum_in_speed_and_its_gradient_matches_central_differences():
    vg = _cost()
    us = np.array([0.6, 1.5, 3.0, 6.0, 12.0, 24.0])
    values = np.array([float(vg(jnp.asarray(u))[0]) for u in us])
    # Slow: T = L/U dominates; fast: P_hit -> 1 (transit variance grows like U).
    i = int(np.argmin(values))
    assert 0 < i < len(us) - 1, values
    for u in (0.8, 2.0):
        u = jnp.asarray(u)
        h = 1e-5 * float(u)  # truncation ~h², roundoff ~1e-16/h
        fd = (vg(u + h)[0] - vg(u - h)[0]) / (2 * h)
        np.testing.assert_allclose(vg(u)[1], fd, rtol=1e-5, atol=1e-9)


def test_optimise_speed_moves_the_speed_down_the_slope_of_j():
    path = planar.BSplinePath(CP, 0.6)
    res = planar.optimise_path(path, OBSTACLES, fxjax.examples.speed_dependent_plant, steps=12,
                               learning_rate=0.1, optimise_speed=True, num_samples=N,
                               speed_bounds=(0.3, 5.0))
    slope = float(_cost()(jnp.asarray(0.6))[1])
    assert slope < 0  # too slow at the start: J falls as U grows
    speed = float(res.path.speed)
    assert 0.6 < speed <= 5.0
    assert float(res.cost[res.best_step]) < float(res.cost[0])
    # The duration is the path's own: T = L / U on the best iterate.
    np.testing.assert_allclose(res.duration[res.best_step],
                               float(res.path.duration(N)), rtol=1e-12)
