"""The quadrature engine (`first_excursion`'s default for a time-invariant plant) against the
joint diffrax solve (`engine="joint"`, the design's one vector field and the reference here).

"Tight" settings: the joint solve at rtol 1e-12, atol 1e-15 (its own error is below 1e-10,
`tests/test_batch.py`); the quadrature at 32 panels of 12 nodes (measured 1e-13 to 2e-12
against that reference on every case below). The contract is 1e-8 in `P_hit`. The default
call (16 panels of 8 nodes) is held to the issue's 1e-6 (measured 3e-9 on Example 1, 1.4e-8
on the one-sided case). Speed is measured in `benchmarks/run.py`, never here.
"""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import fxjax
from reference import central_difference

EX1 = fxjax.examples.example1()
EX2 = fxjax.examples.example2()
TS = EX1.ts(21)
TIGHT_JOINT = dict(engine="joint", rtol=1e-12, atol=1e-15, max_steps=100_000)
TIGHT_QUAD = dict(engine="quadrature", num_panels=32, nodes_per_panel=12)
S = fxjax.SinusoidWall
A1 = np.asarray(EX1.system.A(0.0))
G1 = np.asarray(EX1.system.G(0.0))
COV_STATIONARY = scipy.linalg.solve_continuous_lyapunov(A1, -G1 @ G1.T)

CASES = {
    "example1": (EX1.corridor, None),
    "switch_on_and_upper_removal": (
        fxjax.Corridor(S(-0.55, 0.03, 25.0), S(0.6, -0.05, 40.0), t_on=7.3, t_off_upper=31.7),
        None),
    "removal": (fxjax.Corridor(S(-0.55, 0.03, 25.0), S(0.6, -0.05, 40.0), t_off=22.2), None),
    "piecewise_wall_jumps": (
        fxjax.Corridor(S(-0.55, 0.03, 25.0),
                       fxjax.PiecewiseWall(jnp.array([12.5, 26.1]), [0.6, 0.45, 0.7])), None),
    "many_jumps": (  # a jump every 1.5 s, as a planar corridor's obstacles make
        fxjax.Corridor(-0.5, fxjax.PiecewiseWall(
            jnp.arange(1.0, 39.0, 1.5), [0.55 + 0.05 * np.sin(k) for k in range(27)])), None),
    "one_sided": (fxjax.Corridor(-jnp.inf, S(0.45, 0.05, 30.0)), None),
    "stationary_start": (EX1.corridor, COV_STATIONARY),
}


def solve(case, method="paper", **kw):
    """The quadrature engine unless told otherwise (the default call is the joint solve)."""
    kw.setdefault("engine", "quadrature")
    corridor, cov0 = CASES[case]
    return fxjax.first_excursion(EX1.system, corridor, EX1.t0, EX1.t1, ts=TS, cov0=cov0,
                                 method=method, **kw)


def max_error(a, b):
    return float(np.max(np.abs(np.asarray(a.p_hit) - np.asarray(b.p_hit))))


# ---- which engine runs ---------------------------------------------------------------------


def test_engines_report_which_ran():
    sol = solve("example1")
    # From rest: 16 panels, the first 4 halved and the first 2 of those quartered.
    assert int(sol.stats["quadrature_panels"]) == 24
    assert int(sol.stats["quadrature_nodes"]) == 24 * 15  # the 7/15-point Gauss-Kronrod pair
    # The default is the quadrature for a time-invariant plant without options of the joint
    # solve alone; with one of them, or a time-varying plant, the joint solve. Tolerances
    # belong to both engines.
    default = fxjax.first_excursion(EX1.system, EX1.corridor, EX1.t0, EX1.t1, ts=TS)
    assert int(default.stats["quadrature_panels"]) == 24
    with_rtol = fxjax.first_excursion(EX1.system, EX1.corridor, EX1.t0, EX1.t1, ts=TS,
                                      rtol=1e-8)
    assert "quadrature_panels" in with_rtol.stats
    with_solver = fxjax.first_excursion(EX1.system, EX1.corridor, EX1.t0, EX1.t1, ts=TS,
                                        solver=diffrax.Dopri5())
    assert "quadrature_panels" not in with_solver.stats
    ex2 = fxjax.examples.example2()
    tv = fxjax.first_excursion(ex2.system, ex2.corridor, ex2.t0, ex2.t1,
                               ts=jnp.linspace(ex2.t0, ex2.t1, 5))
    assert "quadrature_panels" not in tv.stats


def test_engine_options_are_checked():
    with pytest.raises(ValueError, match="engine"):
        solve("example1", engine="fast")
    with pytest.raises(ValueError, match="options of the joint solve"):
        solve("example1", engine="quadrature", solver=diffrax.Tsit5())
    with pytest.raises(ValueError, match="num_panels"):
        solve("example1", engine="joint", num_panels=8)
    with pytest.raises(ValueError, match="num_panels"):
        solve("example1", num_panels=0)
    # (A drift or `mean0` is carried by the quadrature engine too: tests/test_drift.py.)


# ---- agreement with the joint solve --------------------------------------------------------


@pytest.mark.parametrize("method", ["paper", "rice"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_quadrature_matches_tight_joint_solve_to_1e8(case, method):
    assert max_error(solve(case, method, **TIGHT_QUAD), solve(case, method, **TIGHT_JOINT)) < 1e-8


# ("depletion", and "auto" which is "depletion" here: its window bends every half period, so
# panels straddling the bends converge only algebraically; tested against the joint engine
# in tests/test_batch.py.)
@pytest.mark.parametrize("method", ["vanmarcke", "envelope", "lookback"])
@pytest.mark.parametrize("case", ["example1", "switch_on_and_upper_removal", "one_sided"])
def test_low_damping_methods_match_tight_joint_solve(case, method):
    # These hazards hold a `min` (Vanmarcke's cap), so C(t) is only piecewise smooth and
    # Gauss-Legendre converges algebraically where the cap switches; 64 panels of 16 nodes.
    quad = solve(case, method, engine="quadrature", num_panels=64, nodes_per_panel=16)
    assert max_error(quad, solve(case, method, **TIGHT_JOINT)) < 1e-8


@pytest.mark.parametrize("case", sorted(CASES))
def test_default_call_matches_tight_joint_solve_to_1e6(case):
    sol = solve(case)
    assert "quadrature_panels" in sol.stats
    assert max_error(sol, solve(case, **TIGHT_JOINT)) < 1e-6


def test_covariance_at_report_times_matches_joint_solve():
    # Σ at the report times: the panels' interpolants of the closed form vs the joint Σ.
    quad, joint = solve("removal", **TIGHT_QUAD), solve("removal", **TIGHT_JOINT)
    np.testing.assert_allclose(quad.cov, joint.cov, rtol=0, atol=1e-11)
    np.testing.assert_allclose(quad.cov_y, joint.cov_y, rtol=0, atol=1e-11)


def test_eager_calls_reuse_the_grid_only_for_the_same_plant_and_times():
    # Un-jitted calls cache the NumPy grid by value: the same plant again gives the same
    # answer; another noise level, horizon or start gives the answer of a fresh jitted solve.
    def eager(scale, t1=40.0, cov0=None):
        system = fxjax.LinearSystem(A1, G1 * scale, np.asarray(EX1.system.C))
        return fxjax.first_excursion(system, EX1.corridor, 0.0, t1, ts=jnp.array([t1]),
                                     cov0=cov0).p_hit

    @jax.jit
    def fresh(scale, t1, cov0):
        system = fxjax.LinearSystem(jnp.asarray(A1), jnp.asarray(G1) * scale,
                                    jnp.asarray(EX1.system.C))
        return fxjax.first_excursion(system, EX1.corridor, 0.0, t1, ts=t1[None],
                                     cov0=cov0).p_hit

    zero = jnp.zeros_like(jnp.asarray(COV_STATIONARY))
    first = eager(1.0)
    np.testing.assert_array_equal(eager(1.0), first)
    for scale, t1, cov0 in ((1.1, 40.0, None), (1.0, 33.0, None), (1.0, 40.0, COV_STATIONARY)):
        got = eager(scale, t1, cov0)
        want = fresh(scale, jnp.asarray(t1), zero if cov0 is None else jnp.asarray(cov0))
        assert abs(float(got[0]) - float(first[0])) > 1e-4
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


def test_vmap_over_corridors_matches_one_at_a_time():
    def p_hit(amp, t_on):
        corridor = fxjax.Corridor(S(-0.55, amp, 25.0), S(0.6, -0.05, 40.0), t_on=t_on)
        return fxjax.first_excursion(EX1.system, corridor, 0.0, 40.0, ts=TS,
                                     engine="quadrature").p_hit

    amps, t_ons = jnp.array([0.01, 0.05]), jnp.array([0.0, 9.5])
    batched = jax.vmap(p_hit)(amps, t_ons)
    loop = np.stack([p_hit(a, t) for a, t in zip(amps, t_ons)])
    np.testing.assert_allclose(batched, loop, rtol=1e-12, atol=1e-15)


def test_float32_default_call():
    ex32 = fxjax.examples.example1(jnp.float32)
    sol = fxjax.first_excursion(ex32.system, ex32.corridor, 0.0, 40.0, ts=TS.astype(jnp.float32),
                                engine="quadrature")
    assert sol.p_hit.dtype == jnp.float32
    assert "quadrature_panels" in sol.stats
    # float32 resolves log P_a ~ 0.05 to a few 1e-9 per operation; measured ~1e-7 here.
    np.testing.assert_allclose(np.asarray(sol.p_hit, np.float64),
                               solve("example1", **TIGHT_JOINT).p_hit, atol=1e-6, rtol=0)


# ---- gradients through the default call ----------------------------------------------------


def check_gradient(f, x, reference=None):
    # Central differences of the same (fixed-node) function, step 1e-5 relative: truncation
    # ~1e-10 relative, rounding ~1e-16 / 1e-5 of log J ~ 3, far below the 1e-5 asked for.
    # `reference`: difference that function instead (the tight joint solve). Otherwise the
    # differences take the value output of the one compiled value-and-gradient program (the
    # same operations as `f`): `f` is not compiled a second time (test time).
    value_and_grad = jax.jit(jax.value_and_grad(f))
    _, grad = value_and_grad(x)
    assert np.all(np.isfinite(grad))
    fd = central_difference(jax.jit(reference) if reference else lambda y: value_and_grad(y)[0],
                            x, 1e-5 * jnp.maximum(1.0, jnp.abs(x)))
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-9)


def wall_log_j(p, **kw):
    """`log J` for the walls' offsets and amplitudes `p[:4]`, a PiecewiseWall break `p[4]`
    (an inward jump) and the switch-on time `p[5]`; quadrature engine unless told."""
    kw.setdefault("engine", "quadrature")
    upper = fxjax.PiecewiseWall(p[4:5], [S(p[2], p[3], 40.0), S(p[2] - 0.1, p[3], 40.0)])
    corridor = fxjax.Corridor(S(p[0], p[1], 25.0), upper, t_on=p[5])
    return fxjax.risk_cost(fxjax.first_excursion(EX1.system, corridor, 0.0, 40.0, ts=TS, **kw),
                           log=True)


def test_gradient_in_wall_parameters_and_jump_times_matches_central_difference():
    # Moving jump times move panel ends: the Leibniz terms come from the node positions.
    check_gradient(wall_log_j, jnp.array([-0.55, 0.03, 0.60, -0.05, 21.3, 7.7]))


def test_gradient_with_jumps_on_panel_ends_matches_the_joint_solve():
    # 20 and 10 are panel ends of the default grid: a jump tied with a panel end. The
    # quadrature is then only one-sidedly differentiable at the 1e-6 level (moving the jump
    # left or right of the panel end changes the quadrature error), so its own central
    # difference is no reference; the tight joint solve's is. Measured 4e-7 relative.
    check_gradient(wall_log_j, jnp.array([-0.55, 0.03, 0.60, -0.05, 20.0, 10.0]),
                   reference=lambda p: wall_log_j(p, **TIGHT_JOINT))


@pytest.mark.parametrize("start", ["rest", "stationary", "drift"])
def test_gradient_in_plant_parameters_matches_central_difference(start):
    # Two entries of A (Eq. 10's yaw row) and the noise intensity: through Van Loan's
    # exponentials, the lattice chain of the panel starts and the node propagators. From rest
    # (the dyadic panels), from a given cov0 (equal panels) and with a constant drift (the
    # mean rides in the same exponentials).
    cov0 = COV_STATIONARY if start == "stationary" else None
    drift = jnp.array([0.002, -0.001, 0.0, 0.0]) if start == "drift" else None

    def log_j(a):
        A = jnp.asarray(A1).at[1, 0].set(a[0]).at[1, 1].set(a[1])
        system = fxjax.LinearSystem(A, jnp.asarray(G1) * a[2], EX1.system.C, drift=drift)
        return fxjax.risk_cost(fxjax.first_excursion(system, EX1.corridor, 0.0, 40.0, ts=TS,
                                                     cov0=cov0, engine="quadrature"), log=True)

    check_gradient(log_j, jnp.array([-0.39, -0.69, 1.0]))


# ---- the closed-form covariance at the nodes -----------------------------------------------


def van_loan_scipy(A, G, t):
    """`(Φ(t), Q(t))` from one scipy `expm` of Van Loan's block (independent of fxjax)."""
    q = A.shape[0]
    E = scipy.linalg.expm(t * np.block([[-A, G @ G.T], [np.zeros((q, q)), A.T]]))
    Phi = E[q:, q:].T
    return Phi, Phi @ E[:q, q:]


@pytest.mark.parametrize("namespace", [np, jnp])
@pytest.mark.parametrize("layout", [
    (16, "dyadic", None),  # the default from rest: three runs on a lattice of h/4
    (16, 1.0, COV_STATIONARY),  # the default from a given cov0: equal panels
    (2, "dyadic", None),  # panels so long that the exponentials need scaling and doubling
    (5, 1.7, COV_STATIONARY),  # a graded layout: every panel its own exponentials, a scan
])
def test_closed_form_covariance_at_the_nodes_matches_scipy_expm(layout, namespace):
    # NumPy inputs: the path of a concrete plant (computed before the engine's program);
    # JAX arrays: the traced path (the scaling behind `lax.cond`, the starts in a scan).
    from fxjax._quadrature._covariance import covariance_closed_form
    from fxjax._quadrature._grid import panel_fractions
    from fxjax._quadrature._rule import gauss_kronrod

    num_panels, grading, cov0 = layout
    cov0 = np.zeros((4, 4)) if cov0 is None else cov0
    b = np.array([0.002, -0.001, 0.0, 0.0])
    mean0 = np.array([0.01, 0.0, 0.02, 0.0])
    system = fxjax.LinearSystem(A1, G1, EX1.system.C, drift=b)
    fractions = panel_fractions(num_panels, grading)
    x = gauss_kronrod(7)[0]
    xp = namespace
    cov, mean, _, _ = covariance_closed_form(system, xp.asarray(0.0), xp.asarray(40.0),
                                             fractions, x, xp.asarray(cov0),
                                             xp.asarray(mean0))
    assert isinstance(cov, np.ndarray) == (namespace is np)
    widths = np.diff(fractions)
    times = 40.0 * (fractions[:-1, None] + widths[:, None] * (x + 1.0) / 2.0)
    Ab = np.block([[A1, b[:, None]], [np.zeros((1, 5))]])
    for p, k in np.ndindex(times.shape):
        Phi, Q = van_loan_scipy(A1, G1, times[p, k])
        np.testing.assert_allclose(cov[p, k], Phi @ cov0 @ Phi.T + Q, rtol=0, atol=1e-13)
        m = scipy.linalg.expm(times[p, k] * Ab) @ np.append(mean0, 1.0)
        np.testing.assert_allclose(mean[p, k], m[:4], rtol=0, atol=1e-14)


@pytest.mark.parametrize("num_gauss", [1, 4, 7, 16])
def test_lagrange_basis_derivative_is_the_derivative_of_its_products(num_gauss):
    # The basis's derivative rule `ℓ'(x) = ℓ(x) D` (exact: `ℓ_k'` has degree N - 2) against
    # forward-mode AD through the product form itself, at random points of the panel and
    # beyond it, and at the nodes; float64 rounding of degree-32 products of O(1) factors.
    from fxjax._quadrature._rule import lagrange_basis, make_rule

    rule = make_rule(num_gauss, jnp.float64)
    x = jnp.concatenate([jax.random.uniform(jax.random.PRNGKey(num_gauss), (25,),
                                            jnp.float64, -1.2, 1.2), rule.nodes])
    rule_derivative = jax.vmap(jax.jacfwd(lambda t: lagrange_basis(t, rule)))(x)
    product_derivative = jax.vmap(jax.jacfwd(lambda t: lagrange_basis.fun(t, rule)))(x)
    scale = float(jnp.max(jnp.abs(product_derivative)))
    np.testing.assert_allclose(rule_derivative, product_derivative, rtol=0,
                               atol=1e-13 * scale)
    # Reverse mode through the rule: the same numbers.
    weights = jnp.cos(jnp.arange(rule.nodes.shape[0]))
    grad = jax.vmap(jax.grad(lambda t: weights @ lagrange_basis(t, rule)))(x)
    np.testing.assert_allclose(grad, product_derivative @ weights, rtol=0, atol=1e-13 * scale)


def test_batch_gradient_in_traced_t1_and_per_candidate_jumps():
    # The planning use: the arrival time T is `t1`, a report time and a removal time, and the
    # walls jump at per-candidate times.
    def corridor_fn(p):
        upper = fxjax.PiecewiseWall(p[1:3], [0.6, 0.5, 0.62])
        return fxjax.Corridor(S(-0.55, p[0], 25.0), upper, t_off=p[3])

    def log_j(x):
        T = x[0]
        params = jnp.stack([jnp.array([x[1], 9.0, 17.5, T]), jnp.array([0.02, x[2], 30.0, T])])
        sol = fxjax.first_excursion_batch(EX1.system, corridor_fn, params, 0.0, T,
                                          ts=T[None])
        return jnp.sum(fxjax.risk_cost(sol, log=True))

    check_gradient(log_j, jnp.array([35.0, 0.03, 11.0]))


def test_batch_with_traced_t1_matches_joint_solve():
    T = 33.3
    corridor = fxjax.Corridor(S(-0.55, 0.03, 25.0),
                              fxjax.PiecewiseWall(jnp.array([9.0, 17.5]), [0.6, 0.5, 0.62]),
                              t_off=T)
    sol = jax.jit(lambda T: fxjax.first_excursion_batch(
        EX1.system, lambda p: corridor, jnp.zeros((1,)), 0.0, T, ts=jnp.linspace(0.0, T, 5),
        num_panels=32, nodes_per_panel=12))(T)
    ref = fxjax.first_excursion(EX1.system, corridor, 0.0, T, ts=jnp.linspace(0.0, T, 5),
                                **TIGHT_JOINT)
    np.testing.assert_allclose(sol.p_hit[0], ref.p_hit, rtol=0, atol=1e-8)
