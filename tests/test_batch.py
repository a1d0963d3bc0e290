"""`first_excursion_batch` against the joint one-vector-field solve `first_excursion`.

The joint solve is the independent reference: it integrates Σ and Λ together with adaptive
Tsit5, whereas the batched path uses a closed-form (or separately solved) Σ and Gauss-Legendre
quadrature of the hazard. "Tight" references use rtol 1e-12; their own error is below 1e-10
(checked by halving the tolerance while writing these tests).
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fxjax

EX1 = fxjax.examples.example1()
EX2 = fxjax.examples.example2()
TS1 = EX1.ts(21)
TS2 = EX2.ts(21)
TIGHT = dict(engine="joint", rtol=1e-12, atol=1e-15, max_steps=100_000)


def sinusoid_corridor(p):
    """Example 1's walls (Eq. 11) with amplitudes `p = (a_L, a_U)`."""
    return fxjax.Corridor(fxjax.SinusoidWall(-0.55, p[0], 25.0),
                          fxjax.SinusoidWall(0.60, p[1], 40.0))


def switched_corridor(p):
    """Example 1's walls switched on at `p[0]`, upper wall removed at `p[1]`."""
    return fxjax.Corridor(fxjax.SinusoidWall(-0.55, 0.03, 25.0),
                          fxjax.SinusoidWall(0.60, -0.05, 40.0), t_on=p[0], t_off_upper=p[1])


def one_sided_corridor(p):
    """Only an upper wall at `p[0]`, moving with amplitude `p[1]`."""
    return fxjax.Corridor(-jnp.inf, fxjax.SinusoidWall(p[0], p[1], 30.0))


def removed_corridor(p):
    """Example 2's walls `±p[0]`, both removed at the shared time 80 (Remark 1)."""
    return fxjax.Corridor(-p[0], p[0], t_off=80.0)


def removed_at_corridor(p):
    """Example 2's walls `±0.5` switched on at `p[0]` and removed at `p[1]` (per candidate)."""
    return fxjax.Corridor(-0.5, 0.5, t_on=p[0], t_off=p[1])


PARAMS1 = jnp.array([[0.03, -0.05], [0.08, 0.06], [0.0, 0.0]])
PARAMS_SWITCH = jnp.array([[10.0, 35.0], [17.3, 29.1]])
PARAMS_ONE = jnp.array([[0.45, 0.05], [0.5, -0.1]])
PARAMS2 = jnp.array([[0.5], [0.42]])
PARAMS2_JUMPS = jnp.array([[2.0, 80.0], [12.7, 63.3]])

CASES = {
    "example1": (EX1, TS1, sinusoid_corridor, PARAMS1),
    "switch_on": (EX1, TS1, switched_corridor, PARAMS_SWITCH),
    "one_sided": (EX1, TS1, one_sided_corridor, PARAMS_ONE),
    "example2": (EX2, TS2, removed_corridor, PARAMS2),
    "example2_jumps": (EX2, TS2, removed_at_corridor, PARAMS2_JUMPS),
}


@functools.cache
def joint(case, i, tight=True, method="paper"):
    ex, ts, fn, params = CASES[case]
    kw = TIGHT if tight else {}
    return fxjax.first_excursion(ex.system, fn(params[i]), ex.t0, ex.t1, ts=ts, method=method,
                                 **kw)


def batch(case, **kw):
    return _batch(case, tuple(sorted(kw.items())))


@functools.cache
def _batch(case, kw):
    ex, ts, fn, params = CASES[case]
    return fxjax.first_excursion_batch(ex.system, fn, params, ex.t0, ex.t1, ts=ts, **dict(kw))


def max_error(case, sol, **kw):
    n = CASES[case][3].shape[0]
    return max(float(jnp.max(jnp.abs(sol.p_hit[i] - joint(case, i, **kw).p_hit)))
               for i in range(n))


@pytest.mark.parametrize("case", sorted(CASES))
def test_batch_matches_tight_joint_solve_to_1e8(case):
    # 32 panels of 8 Gauss-Legendre nodes: quadrature error measured ~1e-11 on these cases,
    # the tight joint reference ~1e-10; 1e-8 is the contract.
    sol = batch(case, num_panels=32)
    assert sol.log_reliability.shape == (CASES[case][3].shape[0], CASES[case][1].shape[0])
    assert max_error(case, sol) < 1e-8


@pytest.mark.parametrize("case", ["example1", "example2_jumps"])
def test_batch_defaults_match_joint_defaults_to_1e6(case):
    # Defaults: joint solve rtol 1e-8 (its error ~1e-8), batch 16x8 nodes (~1e-8 on Example 2
    # with per-candidate switch-on and removal times).
    assert max_error(case, batch(case), tight=False) < 1e-6


def test_batch_covariance_matches_joint_covariance():
    # The shared Σ at the report times: closed form vs the joint solve's Σ (atol 1e-15).
    sol = batch("example1", num_panels=32)
    np.testing.assert_allclose(sol.cov, joint("example1", 0).cov, rtol=0, atol=1e-11)
    np.testing.assert_allclose(sol.cov_y[1], joint("example1", 0).cov_y, rtol=0, atol=1e-11)


def test_closed_form_and_ode_covariance_agree():
    # Same quadrature, Σ from Van Loan's exponential or from diffrax at rtol 1e-10.
    a = batch("example1", num_panels=32)
    b = batch("example1", num_panels=32, covariance="ode")
    np.testing.assert_allclose(a.log_reliability, b.log_reliability, rtol=0, atol=1e-9)


@pytest.mark.parametrize("method", sorted(set(fxjax.available_methods()) | {"paper", "rice"}))
def test_every_registered_method_matches_joint_solve(method):
    # Moving walls (Example 1), so "paper" and "rice" differ; any hazard registered with
    # `register_hazard` goes through the same `hazard_rate` in both solves. Hazards with a
    # `min` in their clumping factor (e.g. "vanmarcke") are only piecewise smooth in t, so
    # the quadrature converges algebraically there: 1e-6 for those.
    smooth = method in ("paper", "rice")
    tol = 1e-8 if smooth else 1e-6
    # The smooth hazards ask for `tol` (the error estimate is held to it); the others on a
    # fixed grid of 32 panels (48 after the dyadic start), their estimate not enforced.
    fixed = dict(max_steps=48, throw=False)
    sol = batch("example1", num_panels=32, method=method, **({} if smooth else fixed))
    np.testing.assert_allclose(sol.p_hit[1], joint("example1", 1, method=method).p_hit,
                               rtol=0, atol=tol)


class ScaledHazard(fxjax.AbstractHazard):
    """A user hazard with plant constants from `init`: the paper's hazard times `|tr A|`."""

    def init(self, system):
        return jnp.abs(jnp.trace(system.A(0.0)))

    def __call__(self, inputs, walls, state):
        return state * fxjax.PaperHazard()(inputs, walls, None)


def test_user_hazard_with_init_state_matches_joint_solve():
    sol = batch("example1", num_panels=32, method=ScaledHazard())
    ex, ts, fn, params = CASES["example1"]
    ref = fxjax.first_excursion(ex.system, fn(params[1]), ex.t0, ex.t1, ts=ts,
                                method=ScaledHazard(), **TIGHT)
    np.testing.assert_allclose(sol.p_hit[1], ref.p_hit, rtol=0, atol=1e-8)
    # The hazard is scaled by |tr A| = 0.865, so P_hit is below the paper's.
    assert float(sol.p_hit[1, -1]) < 0.95 * float(joint("example1", 1).p_hit[-1])


def test_chunked_and_unchunked_batches_agree():
    # 3 candidates in chunks of 2 (padded to 4, evaluated one chunk after another).
    a = batch("example1", num_panels=32, chunk_size=2)
    b = batch("example1", num_panels=32)
    assert a.log_reliability.shape == b.log_reliability.shape == (3, TS1.shape[0])
    np.testing.assert_allclose(a.log_reliability, b.log_reliability, rtol=1e-13, atol=1e-15)


def _total_log_rel(case, params, **kw):
    ex, ts, fn, _ = CASES[case]
    sol = fxjax.first_excursion_batch(ex.system, fn, params, ex.t0, ex.t1, ts=ts, **kw)
    return jnp.sum(sol.log_reliability[:, -1])


@pytest.mark.parametrize("case", ["example2_jumps"])
def test_gradient_matches_central_difference(case):
    # Includes gradients with respect to per-candidate switch-on and removal times, which
    # move panel ends (Leibniz rule through the node positions). Central differences with
    # step 1e-5 have truncation error ~1e-10 relative; the quadrature's own error at 32
    # panels is ~1e-11, so 1e-6 relative is a safe tolerance.
    params = CASES[case][3]
    # One compiled program: the differences take its value output (the same operations).
    value_and_grad = jax.jit(jax.value_and_grad(lambda p: _total_log_rel(case, p,
                                                                         num_panels=32)))
    _, grad = value_and_grad(params)
    assert np.all(np.isfinite(grad))
    h = 1e-5 * jnp.maximum(1.0, jnp.abs(params))
    for idx in np.ndindex(params.shape):
        e = jnp.zeros_like(params).at[idx].set(h[idx])
        fd = (value_and_grad(params + e)[0] - value_and_grad(params - e)[0]) / (2 * h[idx])
        np.testing.assert_allclose(grad[idx], fd, rtol=1e-6, atol=1e-9)


def test_float32_stays_float32():
    ex = fxjax.examples.example1(jnp.float32)
    sol = fxjax.first_excursion_batch(ex.system, sinusoid_corridor,
                                      PARAMS1.astype(jnp.float32), ex.t0, ex.t1, ts=ex.ts(5))
    assert sol.log_reliability.dtype == jnp.float32
    assert np.all(np.isfinite(sol.log_reliability))
    np.testing.assert_allclose(sol.p_hit[0], joint("example1", 0).p_hit[::5], atol=1e-4)


# ---- bad input -------------------------------------------------------------------------------


def test_params_without_batch_axis_is_rejected():
    with pytest.raises(ValueError, match="leading batch axis"):
        fxjax.first_excursion_batch(EX1.system, sinusoid_corridor, jnp.asarray(0.1), 0.0, 40.0,
                                    ts=TS1)


def test_params_with_disagreeing_batch_sizes_is_rejected():
    with pytest.raises(ValueError, match="batch size"):
        fxjax.first_excursion_batch(EX1.system, lambda p: sinusoid_corridor(p["a"]),
                                    {"a": jnp.zeros((3, 2)), "b": jnp.zeros(4)}, 0.0, 40.0,
                                    ts=TS1)


def test_corridor_fn_must_return_a_corridor():
    with pytest.raises(TypeError, match="must return a fxjax.Corridor"):
        fxjax.first_excursion_batch(EX1.system, lambda p: p, PARAMS1, 0.0, 40.0, ts=TS1)


@pytest.mark.parametrize("kw, match", [
    (dict(num_panels=0), "num_panels"),
    (dict(nodes_per_panel=40), "nodes_per_panel"),
    (dict(grading=0.5), "grading"),
    (dict(covariance="exact"), "covariance"),
    (dict(chunk_size=0), "chunk_size"),
])
def test_bad_options_are_rejected(kw, match):
    with pytest.raises(ValueError, match=match):
        batch("example1", **kw)


def test_closed_form_needs_a_time_invariant_plant():
    with pytest.raises(ValueError, match="time-invariant"):
        batch("example2", covariance="closed_form")


def test_crossed_walls_in_one_candidate_raise():
    params = jnp.array([[0.03, -0.05], [1.3, 0.0]])  # second: d_L = -0.55 + 1.3 sin > d_U

    def fn(p):
        return fxjax.Corridor(fxjax.SinusoidWall(-0.55, p[0], 25.0), 0.6)

    with pytest.raises(eqx.EquinoxRuntimeError, match="d_L"):
        fxjax.first_excursion_batch(EX1.system, fn, params, 0.0, 40.0, ts=TS1)


def test_shared_t_on_outside_horizon_is_rejected():
    with pytest.raises(ValueError, match="t_on"):
        fxjax.first_excursion_batch(
            EX1.system, lambda p: fxjax.Corridor(-p[0], 0.6, t_on=50.0), jnp.ones((2, 1)),
            0.0, 40.0, ts=TS1)


class _DeclaredRemovedAt(fxjax.CorridorFunction):
    """`removed_at_corridor` as a `CorridorFunction` that declares its jump times follow `p`."""

    jumps_follow_params = True
    half_width: float = 0.5

    def __call__(self, p):
        return fxjax.Corridor(-self.half_width, self.half_width, t_on=p[0], t_off=p[1])


class _DeclaredShared(fxjax.CorridorFunction):
    """`removed_corridor` (a shared removal time) declared as following `p`: the declaration
    only skips the probe; the shared jump then splits each candidate's own panels."""

    jumps_follow_params = True

    def __call__(self, p):
        return removed_corridor(p)


def test_corridor_function_declaring_jumps_that_follow_params_matches_plain_function():
    ex, ts, _, params = CASES["example2_jumps"]
    declared = fxjax.first_excursion_batch(ex.system, _DeclaredRemovedAt(), params, ex.t0,
                                           ex.t1, ts=ts)
    plain = batch("example2_jumps")
    np.testing.assert_allclose(declared.p_hit, plain.p_hit, rtol=0, atol=1e-12)
    ex, ts, _, params = CASES["example2"]
    shared = fxjax.first_excursion_batch(ex.system, _DeclaredShared(), params, ex.t0, ex.t1,
                                         ts=ts)
    assert max_error("example2", shared) < 1e-6
    assert not fxjax.CorridorFunction.jumps_follow_params
