"""The default (quadrature) engine vouches for its answers: an embedded Gauss-Kronrod error
estimate of `P_hit`, a grid chosen from the problem and refined on concrete inputs, and under
`jit` a clear error (`throw=True`) or `RESULTS.quadrature_tolerance_not_met`
(`throw=False`) when the estimate misses. A silent miss fails these tests."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fxjax
import random_corridors as rc

EX1 = fxjax.examples.example1()
MISS = "error estimate of P_hit exceeds"


def _check_answer_or_refusal(solve, reference, tol):
    """The default either meets `tol` at every report time or raises the clear error."""
    try:
        p = np.asarray(solve().p_hit).reshape(-1)
    except eqx.EquinoxRuntimeError as e:
        assert MISS in str(e) and "engine='joint'" in str(e)
        return "raised"
    err = np.abs(p - reference)
    assert np.all(err <= tol), f"silent miss: error {err.max():.2e} > tolerance {tol.max():.2e}"
    return "ok"


# Random corridors drawn as users' problems come (several plants, damping 0.05-0.8, wall
# periods down to a tenth of the plant's period, horizons up to 10⁴ natural periods, t_on,
# jumps, one-sided walls, cov0); the benchmark runs 60 of them, CI these.
@pytest.mark.parametrize("seed", range(8))
def test_default_meets_its_tolerance_on_random_corridors(seed):
    case = rc.draw(np.random.default_rng(1000 + seed))
    ref = np.asarray(rc.reference(case))
    tol = rc.tolerance(ref)
    single = _check_answer_or_refusal(lambda: fxjax.first_excursion(
        case.system, case.corridor(), 0.0, case.t1, ts=case.ts, cov0=case.cov0), ref, tol)
    batch = _check_answer_or_refusal(lambda: fxjax.first_excursion_batch(
        case.system, case.corridor_fn(), case.packed()[None], 0.0, case.t1, ts=case.ts,
        cov0=case.cov0), ref, tol)
    assert (single, batch) == ("ok", "ok"), case.description  # concrete inputs: it refines


def _fast_walls(period, level=0.6):
    return fxjax.Corridor(fxjax.SinusoidWall(-level, 0.1, period),
                          fxjax.SinusoidWall(level, 0.1, period))


@pytest.mark.parametrize("period, t1", [(2.0, 40.0), (4.0, 40.0), (10.0, 1682.0)])
def test_fast_walls_and_long_horizons_on_example_1s_plant(period, t1):
    ts = jnp.linspace(0.0, t1, 9)
    corridor = _fast_walls(period)
    ref = np.asarray(fxjax.first_excursion(EX1.system, corridor, 0.0, t1, ts=ts,
                                           engine="joint", rtol=1e-11, atol=1e-14,
                                           max_steps=1_000_000).p_hit)
    sol = fxjax.first_excursion(EX1.system, corridor, 0.0, t1, ts=ts)
    assert np.all(np.abs(np.asarray(sol.p_hit) - ref) <= rc.tolerance(ref))
    assert sol.result == fxjax.RESULTS.successful
    batch = fxjax.first_excursion_batch(EX1.system, lambda p: _fast_walls(period, p),
                                        jnp.array([0.6]), 0.0, t1, ts=ts)
    assert np.all(np.abs(np.asarray(batch.p_hit[0]) - ref) <= rc.tolerance(ref))


def test_error_estimate_is_reported_and_bounds_the_error_of_a_coarse_grid():
    ts = jnp.linspace(0.0, 40.0, 5)
    corridor = _fast_walls(2.0)
    ref = np.asarray(fxjax.first_excursion(EX1.system, corridor, 0.0, 40.0, ts=ts,
                                           engine="joint", rtol=1e-11, atol=1e-14).p_hit)
    sol = fxjax.first_excursion(EX1.system, corridor, 0.0, 40.0, ts=ts, num_panels=8,
                                max_steps=8, throw=False)
    estimate = np.asarray(sol.stats["error_estimate"])
    err = np.abs(np.asarray(sol.p_hit) - ref)
    assert estimate.shape == ts.shape and np.all(estimate >= 0)
    assert err[-1] > 1e-8  # a grid too coarse for the default tolerance ...
    assert np.all(err <= estimate + 1e-12)  # ... whose error the estimate bounds
    assert sol.result == fxjax.RESULTS.quadrature_tolerance_not_met


def test_max_steps_bounds_the_panels_and_a_miss_is_not_silent():
    ts = jnp.array([0.0, 1e6])
    with pytest.raises(eqx.EquinoxRuntimeError, match=r"max_steps=64"):
        fxjax.first_excursion(EX1.system, EX1.corridor, 0.0, 1e6, ts=ts, max_steps=64)
    sol = fxjax.first_excursion(EX1.system, EX1.corridor, 0.0, 1e6, ts=ts, max_steps=64,
                                throw=False)
    assert int(sol.stats["quadrature_panels"]) <= 64 + 1
    assert sol.result == fxjax.RESULTS.quadrature_tolerance_not_met
    assert np.all(np.isfinite(np.asarray(sol.p_hit)))
    with pytest.raises(eqx.EquinoxRuntimeError, match=MISS):
        fxjax.first_excursion_batch(EX1.system, lambda p: EX1.corridor, jnp.zeros((2, 1)),
                                    0.0, 1e6, ts=ts, max_steps=64)


@functools.partial(jax.jit, static_argnames="throw")
def _traced_period(period, throw):
    ts = jnp.linspace(0.0, 400.0, 5)
    return fxjax.first_excursion(EX1.system, _fast_walls(period), 0.0, 400.0, ts=ts,
                                 throw=throw)


def test_under_jit_a_grid_that_cannot_be_refined_raises_or_reports():
    # The walls' period is traced: the grid cannot follow it, and 24 panels are too few
    # for a 2 s period over 400 s.
    with pytest.raises(eqx.EquinoxRuntimeError, match="engine='joint'"):
        _traced_period(jnp.asarray(2.0), True)
    sol = _traced_period(jnp.asarray(2.0), False)
    assert sol.result == fxjax.RESULTS.quadrature_tolerance_not_met
    assert np.all(np.isfinite(np.asarray(sol.p_hit)))
    # A slow wall on the same grid is within tolerance and says so.
    assert _traced_period(jnp.asarray(400.0), True).result == fxjax.RESULTS.successful


def test_batch_under_jit_raises_or_reports():
    ts = jnp.linspace(0.0, 400.0, 5)

    @functools.partial(jax.jit, static_argnames="throw")
    def batch(periods, throw):
        return fxjax.first_excursion_batch(EX1.system, _fast_walls, periods, 0.0, 400.0,
                                           ts=ts, throw=throw)

    periods = jnp.array([400.0, 2.0])
    with pytest.raises(eqx.EquinoxRuntimeError, match=MISS):
        batch(periods, True)
    sol = batch(periods, False)
    assert list(np.asarray(sol.result._value)) == [
        fxjax.RESULTS.successful._value, fxjax.RESULTS.quadrature_tolerance_not_met._value]


# ------------------------------------------------------------------------- callables as walls

def _wall(p, t, sign):
    return sign * p[0] + p[1] * jnp.sin(2 * jnp.pi * t / 25.0)


def _lambdas(p):
    return fxjax.Corridor(lambda t: -p[0] + p[1] * jnp.sin(2 * jnp.pi * t / 25.0),
                          lambda t: p[0] + p[1] * jnp.sin(2 * jnp.pi * t / 25.0))


def _closures(p):
    def lower(t):
        return _wall(p, t, -1.0)

    def upper(t):
        return _wall(p, t, 1.0)
    return fxjax.Corridor(lower, upper)


def _partials(p):
    return fxjax.Corridor(functools.partial(_wall, p, sign=-1.0),
                          functools.partial(_wall, p, sign=1.0))


def _sinusoids(p):
    return fxjax.Corridor(fxjax.SinusoidWall(-p[0], p[1], 25.0),
                          fxjax.SinusoidWall(p[0], p[1], 25.0))


@pytest.mark.parametrize("corridor_fn", [_lambdas, _closures, _partials],
                         ids=["lambda", "closure", "partial"])
def test_callables_as_walls_in_both_engines(corridor_fn):
    ts = jnp.linspace(0.0, 40.0, 5)
    params = jnp.array([[0.6, 0.05], [0.55, -0.03]])
    ref = np.stack([np.asarray(fxjax.first_excursion(
        EX1.system, _sinusoids(p), 0.0, 40.0, ts=ts, engine="joint", rtol=1e-11,
        atol=1e-14).p_hit) for p in params])
    tol = rc.tolerance(ref)
    batch = fxjax.first_excursion_batch(EX1.system, corridor_fn, params, 0.0, 40.0, ts=ts)
    assert np.all(np.abs(np.asarray(batch.p_hit) - ref) <= tol)
    single = fxjax.first_excursion(EX1.system, corridor_fn(params[0]), 0.0, 40.0, ts=ts)
    assert np.all(np.abs(np.asarray(single.p_hit) - ref[0]) <= tol[0])


# ------------------------------------------------------------------ options mean one thing

def test_tolerances_set_the_accuracy_of_p_hit_in_the_default_engine():
    ts = jnp.linspace(0.0, 40.0, 5)
    corridor = _fast_walls(2.0)
    loose = fxjax.first_excursion(EX1.system, corridor, 0.0, 40.0, ts=ts, rtol=1e-3,
                                  atol=1e-6)
    tight = fxjax.first_excursion(EX1.system, corridor, 0.0, 40.0, ts=ts, rtol=1e-10,
                                  atol=1e-13)
    assert "quadrature_panels" in loose.stats and "quadrature_panels" in tight.stats
    assert int(loose.stats["quadrature_panels"]) < int(tight.stats["quadrature_panels"])
    p = np.asarray(tight.p_hit)
    assert np.all(np.asarray(loose.stats["error_estimate"]) <= 1e-6 + 1e-3 * p)
    assert np.all(np.asarray(tight.stats["error_estimate"]) <= 1e-13 + 1e-10 * p)


@pytest.mark.parametrize("kw, match", [
    (dict(engine="quadrature", dt0=0.1), "options of the joint solve"),
    (dict(max_steps=0), "max_steps"),
    (dict(engine="joint", num_panels=32), "options of `engine='quadrature'`"),
    (dict(nodes_per_panel=17), "nodes_per_panel"),
])
def test_options_an_engine_would_ignore_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        fxjax.first_excursion(EX1.system, EX1.corridor, 0.0, 40.0, ts=jnp.array([40.0]), **kw)
