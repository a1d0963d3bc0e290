"""Speed as a decision: a plant whose disturbance grows with `U`
(`fxjax.examples.speed_dependent_plant`), `J(U)` with an interior optimum from the stationary
state, its gradient in `U` against central differences, and
`optimise_path(..., optimise_speed=True)` descending in `U` within its bounds."""

import dataclasses
import functools
import inspect
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import fxjax
from fxjax import planar
from reference import json_from_python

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
                                     num_samples=N, cov0="stationary")
    return jax.jit(jax.value_and_grad(cost), compiler_options=planar.compiler_options())


def test_cost_has_an_interior_optimum_in_speed_and_its_gradient_matches_central_differences():
    vg = _cost()
    us = np.array([0.6, 1.2, 2.0, 3.0, 6.0])
    values = np.array([float(vg(jnp.asarray(u))[0]) for u in us])
    # Under way (stationary start): slow, T = L/U dominates; fast, P_hit -> 1 (the
    # stationary variance grows like U⁴). Measured at U = 1, 1.5, 2, 3, 6: J = 20.1, 14.1,
    # 12.6, 19.3, 78.9.
    i = int(np.argmin(values))
    assert 0 < i < len(us) - 1, values
    for u in (1.5, 2.5):
        u = jnp.asarray(u, jnp.float64)  # not weakly typed: the program compiled above
        h = 1e-5 * float(u)  # truncation ~h², roundoff ~1e-16/h
        fd = (vg(u + h)[0] - vg(u - h)[0]) / (2 * h)
        np.testing.assert_allclose(vg(u)[1], fd, rtol=1e-5, atol=1e-9)


def test_optimise_speed_moves_the_speed_and_clips_it_to_its_bounds():
    # With a plant that does not depend on U, J = T / (1 - P_hit) falls as U grows, so the
    # descent in log U runs to the upper bound and stays there (clipped), while the control
    # points are still optimised. (The speed-dependent plant's optimum is in the notebook.)
    path = planar.BSplinePath(CP, 0.6)
    res = planar.optimise_path(path, OBSTACLES, fxjax.examples.example1().system, steps=8,
                               learning_rate=0.2, optimise_speed=True, num_samples=N,
                               speed_bounds=(0.3, 1.2))
    speeds = float(res.path.speed)
    np.testing.assert_allclose(speeds, 1.2, rtol=1e-12)
    assert float(res.cost[res.best_step]) < float(res.cost[0])
    np.testing.assert_allclose(res.duration[res.best_step], float(res.path.duration(N)),
                               rtol=1e-12)


def test_optimiser_program_has_no_host_callback_so_the_persistent_cache_can_keep_it():
    # `eqx.error_if` is a host callback, which JAX's persistent compilation cache refuses;
    # the optimiser checks its plant and starts on concrete values and its iterates in the
    # program (rejected steps), and the engine reports failed checks as a result code.
    from fxjax.planar import _optimise

    system = fxjax.examples.example1().system
    batch = 2
    options = _optimise._CostOptions(
        num_samples=N, cov0=None, method="paper", engine="batch", num_panels=16,
        nodes_per_panel=4, max_jumps=8, current=None, current_input=None, solve_kwargs=())
    run = functools.partial(_optimise._run, steps=1, fix_ends=True, optimise_speed=False)
    jaxpr = jax.make_jaxpr(lambda cps: run(
        cps, jnp.ones(batch), jnp.ones(batch, bool), jnp.full(batch, -1.0),
        jnp.full(batch, 1.0), tuple(OBSTACLES), system, optax.adam(0.05), options))(
        jnp.stack([CP, CP]))
    assert "callback" not in str(jaxpr)


NAN_MODE = textwrap.dedent("""
    import json
    import jax, jax.numpy as jnp
    jax.config.update("jax_enable_x64", True)
    import fxjax
    from fxjax import planar
    banks = [planar.Polyline([[-2.0, -2.0], [22.0, -2.0]]),
             planar.Polyline([[-2.0, 2.0], [22.0, 2.0]])]
    obstacles = banks + [planar.Disc([10.0, 0.8], 0.5)]
    cp = jnp.stack([jnp.linspace(0.0, 20.0, 6), jnp.zeros(6)], -1)
    f = jax.jit(jax.value_and_grad(lambda cp: planar.path_risk_cost(
        planar.BSplinePath(cp, 0.5), obstacles, fxjax.examples.example1().system,
        num_samples=48)))
    ok, g_ok = f(cp)
    bad, g_bad = f(cp.at[2:4, 1].set(0.8))  # through the rock
    print(json.dumps(dict(callbacks=f.lower(cp).as_text().count("callback"),
                          ok=float(ok), g_ok=bool(jnp.all(jnp.isfinite(g_ok))),
                          bad=float(bad), g_bad=bool(jnp.all(jnp.isnan(g_bad))))))
""")


@pytest.mark.timeout(300)
def test_with_eqx_on_error_nan_a_users_jit_has_no_callback_and_a_failed_check_is_nan():
    # The documented way to let JAX's persistent cache keep a jit of `path_risk_cost` of the
    # user's own: equinox's checks as NaN (no host callback). A failed path check must then
    # make the value NaN, not leave a finite cost of wrong walls (the checks ride on the
    # walls' signs, which every wall value depends on).
    res = json_from_python(NAN_MODE, dict(EQX_ON_ERROR="nan"), timeout=280)
    assert res["callbacks"] == 0
    assert np.isfinite(res["ok"]) and res["g_ok"]
    assert np.isnan(res["bad"]) and res["g_bad"]


def test_optimise_path_and_paths_take_the_same_options_as_the_cost():
    # One home for the options: both optimisers gather their keywords into one options
    # object, so their keyword-only parameters and defaults must agree with each other, and
    # the cost's options with `path_risk_cost`'s.
    from fxjax.planar import _optimise

    def keywords(fn):
        return {name: p.default for name, p in inspect.signature(fn).parameters.items()
                if p.kind in (p.KEYWORD_ONLY, p.VAR_KEYWORD)}

    one, many = keywords(planar.optimise_path), keywords(planar.optimise_paths)
    assert one == many
    cost = keywords(planar.path_risk_cost)
    shared = {f.name for f in dataclasses.fields(_optimise._CostOptions)}
    assert shared <= set(cost) and shared <= set(one)
    assert all(cost[name] == one[name] for name in shared)
    descent = {f.name for f in dataclasses.fields(_optimise._DescentOptions)} - {"cost"}
    assert descent <= set(one) and not descent & set(cost)
