"""A uniform cross-current on a planar path (`fxjax.planar.current_drift`, `current=` of the
planar costs): the batched cost against the joint solve with the same drift, and the
optimiser moving the path upstream."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fxjax
from fxjax import planar

SYSTEM = fxjax.examples.example1().system  # state [v, r, y, ψ], C = e_y
BANKS = (planar.Polyline([[-1.0, -1.0], [21.0, -1.0]]),
         planar.Polyline([[-1.0, 1.0], [21.0, 1.0]]))
WIGGLE = jnp.stack([jnp.linspace(0.0, 20.0, 6), jnp.array([0.0, 0.1, -0.1, 0.15, 0.0, 0.0])],
                   -1)
STRAIGHT = jnp.stack([jnp.linspace(0.0, 20.0, 6), jnp.zeros(6)], -1)
CURRENT = jnp.array([0.0, -0.02])  # towards the lower bank (y = -1)
NS = 96


def test_current_drift_is_the_normal_component_along_the_cross_track_state():
    # A path along +x has the left normal +y: c_n = c_y, and b = c_n e_y (C = e_y). Along a
    # slanted path the normal turns: c_n = c · n.
    d = planar.current_drift(planar.BSplinePath(STRAIGHT, 1.0), CURRENT, SYSTEM,
                             num_samples=NS)
    np.testing.assert_allclose(d(3.0), [0.0, 0.0, -0.02, 0.0], atol=1e-15)
    slant = jnp.stack([jnp.linspace(0.0, 6.0, 5), jnp.linspace(0.0, 8.0, 5)], -1)
    d = planar.current_drift(planar.BSplinePath(slant, 2.0), jnp.array([1.0, 0.5]), SYSTEM,
                             num_samples=NS)
    np.testing.assert_allclose(d.normal_component(2.0), (-0.8 + 0.5 * 0.6), atol=1e-12)
    with pytest.raises(ValueError, match="current"):
        planar.current_drift(planar.BSplinePath(slant, 2.0), jnp.zeros(3), SYSTEM)
    with pytest.raises(ValueError, match="current_input"):
        planar.current_drift(planar.BSplinePath(slant, 2.0), CURRENT, SYSTEM,
                             current_input=jnp.zeros(2))


def test_batched_cost_with_a_current_equals_the_joint_solve_with_its_drift():
    # The batched engine (shared Σ, the path's own mean from its drift) against the tight
    # joint solve of `LinearSystem(drift=current_drift(...))` on the same corridor. The
    # current raises P_hit: the closed loop settles at a downstream offset of
    # -(A⁻¹ b)_y = -0.16 (no integral action).
    path = planar.BSplinePath(WIGGLE, 1.0)
    cost = planar.path_risk_cost(path, BANKS, SYSTEM, num_samples=NS, current=CURRENT)
    corridor = planar.corridor_from_path(path, BANKS, num_samples=NS)
    drifted = fxjax.LinearSystem(SYSTEM.A, SYSTEM.G, SYSTEM.C,
                                 drift=planar.current_drift(path, CURRENT, SYSTEM,
                                                            num_samples=NS))
    T = path.duration(NS)
    tight = dict(ts=T[None], engine="joint", rtol=1e-11, atol=1e-14, max_steps=100_000)
    joint = fxjax.first_excursion(drifted, corridor, 0.0, T, **tight)
    np.testing.assert_allclose(float(cost), float(jnp.log(T) - joint.log_reliability[-1]),
                               rtol=0, atol=1e-8)
    still = fxjax.first_excursion(SYSTEM, corridor, 0.0, T, **tight)
    assert float(joint.p_hit[-1]) > 3 * float(still.p_hit[-1])
    assert -0.2 < float(joint.mean_y[-1]) < -0.1


def test_an_eager_cost_solves_its_fixed_grid_once_as_under_jit(monkeypatch):
    # On concrete values the planar cost keeps its fixed grid (no refinement to the engine's
    # tolerance, which compiled a program for each grid tried): one compiled program, and
    # the value of the jitted cost up to rounding.
    from fxjax import _batch

    def refinement(*args, **kwargs):
        raise AssertionError("the planar cost refined its grid")

    monkeypatch.setattr(_batch, "refine_grid", refinement)
    path = planar.BSplinePath(WIGGLE, 1.0)

    def cost(path):
        return planar.path_risk_cost(path, BANKS, SYSTEM, num_samples=NS, current=CURRENT)

    np.testing.assert_allclose(cost(path), jax.jit(cost)(path), rtol=1e-13)


def test_the_optimiser_moves_the_path_upstream_against_a_cross_current():
    # Symmetric channel, straight start: without a current the gradient is zero by symmetry
    # and the path stays put; with the current pushing towards y = -1 the interior control
    # points move to y > 0 (upstream; least near the start, where the mean offset has not
    # built up yet: measured 0.009, 0.035, 0.064, 0.058 after 4 steps) and J falls. Both
    # runs share one compiled optimiser (a zero current is the same trace).
    runs = {}
    for name, current in (("still", jnp.zeros(2)), ("current", CURRENT)):
        runs[name] = planar.optimise_path(planar.BSplinePath(STRAIGHT, 1.0), BANKS, SYSTEM,
                                          steps=4, learning_rate=0.05, num_samples=NS,
                                          current=current)
    lateral = {k: np.asarray(r.path.control_points[1:-1, 1]) for k, r in runs.items()}
    assert np.all(np.abs(lateral["still"]) < 1e-6)
    assert np.all(lateral["current"] > 0.004) and lateral["current"].mean() > 0.03
    cost = np.asarray(runs["current"].cost)
    assert cost[-1] < cost[0]
