"""Regions (a two-channel output inside a convex polygon): the exact reductions to the scalar
`"rice"` engine, `P(y ∈ F)` against adaptive quadrature, jumps, gradients against central
differences, jit/vmap/float32, and the input checks."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.stats

import fxjax
from fxjax._region import intersect_polygons
from fxjax._region_hazard import RegionHazard, log_prob_in_region, region_hazard
from fxjax._region_montecarlo import grid_bias
from region_cases import CASES, NarrowingHexagon

TIGHT = dict(rtol=1e-10, atol=1e-13)
T1 = 12.0
TS = jnp.linspace(0.0, T1, 7)


def oscillator(omega, zeta, g):
    return (np.array([[0.0, 1.0], [-omega**2, -2 * zeta * omega]]), np.array([[0.0], [g]]))


A1, G1 = oscillator(1.0, 0.3, 0.6)
A2, G2 = oscillator(1.7, 0.4, 0.9)
C2 = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
# Two independent oscillators observed together, and each on its own.
INDEPENDENT = fxjax.LinearSystem(np.block([[A1, np.zeros((2, 2))], [np.zeros((2, 2)), A2]]),
                                 np.block([[G1, np.zeros((2, 1))], [np.zeros((2, 1)), G2]]),
                                 C2)
CHANNEL1 = fxjax.LinearSystem(A1, G1, np.array([1.0, 0.0]))
CHANNEL2 = fxjax.LinearSystem(A2, G2, np.array([1.0, 0.0]))


def rectangle(lo1, hi1, lo2, hi2):
    return jnp.stack([jnp.stack([lo1, lo2]), jnp.stack([hi1, lo2]), jnp.stack([hi1, hi2]),
                      jnp.stack([lo1, hi2])])


class MovingRectangle(eqx.Module):
    """`[d_L1(t), d_U1(t)] × [d_L2, d_U2]` with sinusoidal walls in channel 1."""

    walls1: tuple
    half2: jax.Array

    def __call__(self, t):
        lo, hi = (w(t) for w in self.walls1)
        return rectangle(lo, hi, -self.half2, self.half2)


def rice(system, corridor, **kw):
    return fxjax.first_excursion(system, corridor, 0.0, T1, ts=TS, method="rice",
                                 engine="joint", **TIGHT, **kw)


def test_independent_channels_in_a_moving_rectangle_are_the_product_of_two_1d_rice_solves():
    """For independent channels and an axis-aligned rectangle the flux through each edge is
    the scalar Rice flux of its wall times the other channel's inside probability, so
    `h = h₁ + h₂` and `P_a = P_a¹ P_a²`, also with moving walls, a switch-on and a `cov0`
    (the joint engine here; the other reductions run in the default quadrature engine)."""
    walls1 = (fxjax.SinusoidWall(-0.9, 0.15, 5.0), fxjax.SinusoidWall(1.1, 0.2, 3.0, 1.0))
    region = fxjax.ConvexPolygon(MovingRectangle(walls1, jnp.asarray(0.8)), t_on=2.0)
    cov0 = 0.05 * np.eye(4)
    sol = fxjax.first_excursion(INDEPENDENT, region, 0.0, T1, ts=TS, cov0=cov0, engine="joint",
                                **TIGHT)
    r1 = rice(CHANNEL1, fxjax.Corridor(*walls1, t_on=2.0), cov0=cov0[:2, :2])
    r2 = rice(CHANNEL2, fxjax.Corridor(-0.8, 0.8, t_on=2.0), cov0=cov0[2:, 2:])
    assert float(sol.p_hit[-1]) > 0.5  # a real test: most paths leave
    np.testing.assert_allclose(sol.reliability, r1.reliability * r2.reliability, rtol=0,
                               atol=1e-9)
    assert sol.cov_y.shape == (TS.shape[0], 2, 2)


def test_a_rectangle_very_wide_in_one_channel_is_the_1d_corridor():
    region = fxjax.ConvexPolygon(rectangle(*map(jnp.asarray, (-0.7, 0.9, -1e4, 1e4))))
    sol = fxjax.first_excursion(INDEPENDENT, region, 0.0, T1, ts=TS, **TIGHT)
    ref = rice(CHANNEL1, fxjax.Corridor(-0.7, 0.9))
    assert float(ref.p_hit[-1]) > 0.5
    np.testing.assert_allclose(sol.reliability, ref.reliability, rtol=0, atol=1e-9)
    # risk_cost is unchanged: J = T / (1 - P_hit(T)) of the region's solution.
    np.testing.assert_allclose(fxjax.risk_cost(sol), T1 / float(sol.reliability[-1]),
                               rtol=1e-12)


def test_a_jumping_rectangle_is_the_product_of_1d_piecewise_walls():
    """A `PiecewiseRegion` break multiplies `P_a` by `P(F⁻ ∩ F⁺)/P(F⁻)`: for a rectangle
    that narrows in channel 1 and widens in channel 2, the product of the scalar jump laws."""
    before = rectangle(*map(jnp.asarray, (-1.2, 1.2, -0.7, 0.7)))
    after = rectangle(*map(jnp.asarray, (-1.0, 0.8, -0.9, 0.9)))
    region = fxjax.PiecewiseRegion(6.0, [before, after])
    sol = fxjax.first_excursion(INDEPENDENT, region, 0.0, T1, ts=TS, **TIGHT)
    r1 = rice(CHANNEL1, fxjax.Corridor(fxjax.PiecewiseWall(6.0, [-1.2, -1.0]),
                                       fxjax.PiecewiseWall(6.0, [1.2, 0.8])))
    r2 = rice(CHANNEL2, fxjax.Corridor(fxjax.PiecewiseWall(6.0, [-0.7, -0.9]),
                                       fxjax.PiecewiseWall(6.0, [0.7, 0.9])))
    np.testing.assert_allclose(sol.reliability, r1.reliability * r2.reliability, rtol=0,
                               atol=1e-9)


def _slice_bounds(vertices, x):
    """`(y₂ low, y₂ high)` of the convex polygon's vertical slice at `y₁ = x`."""
    ys = []
    vertices = np.asarray(vertices)
    for a, b in zip(vertices, np.roll(vertices, -1, axis=0)):
        if (a[0] - x) * (b[0] - x) <= 0 and a[0] != b[0]:
            ys.append(a[1] + (x - a[0]) / (b[0] - a[0]) * (b[1] - a[1]))
    return min(ys), max(ys)


def _prob_dblquad(vertices, S):
    """`P(y ∈ F)` by scipy's adaptive 2-D quadrature over vertical slices (the reference)."""
    Sinv = np.linalg.inv(S)
    c = 1 / (2 * np.pi * np.sqrt(np.linalg.det(S)))

    def bounds(x):
        return _slice_bounds(vertices, x)

    def f(y, x):
        v = np.array([x, y])
        return c * np.exp(-0.5 * v @ Sinv @ v)

    return scipy.integrate.dblquad(f, vertices[:, 0].min(), vertices[:, 0].max(),
                                   lambda x: bounds(x)[0], lambda x: bounds(x)[1],
                                   epsabs=1e-14, epsrel=1e-12)[0]


@pytest.mark.parametrize("shape", [(1.5, 1.0, 0.2, -0.1, 0.0), (1.5, 1.0, 1.4, 0.3, 0.0),
                                   (30.0, 1.0, 0.0, 0.0, 0.0), (30.0, 1.0, 0.0, 0.0, 0.4)])
def test_prob_in_a_correlated_hexagon_matches_adaptive_quadrature(shape):
    """Origin inside and, shifted, outside the hexagon (the signed triangle decomposition);
    and long thin hexagons, whose tip edges lie on lines close to the origin but wholly
    beyond the window `|u| ≤ 9` along them (their mass is the closed-form arctangent)."""
    a, b, dx, dy, angle = shape
    theta = np.linspace(0, 2 * np.pi, 7)[:-1]
    vertices = np.stack([a * np.cos(theta), b * np.sin(theta)], -1)
    c, s = np.cos(angle), np.sin(angle)
    vertices = vertices @ np.array([[c, s], [-s, c]]) + np.array([dx, dy])
    S = np.array([[1.0, 0.3], [0.3, 0.5]])
    p = float(jnp.exp(log_prob_in_region(jnp.asarray(vertices), jnp.asarray(S))))
    np.testing.assert_allclose(p, _prob_dblquad(vertices, S), rtol=1e-11)


@pytest.mark.parametrize("half", [(1000.0, 1.0), (1000.0, 3.99), (4.5, 1e4), (20.0, 30.0),
                                  (0.05, 0.1)])
def test_prob_in_a_rectangle_is_the_product_to_relative_rounding(half):
    """`log P` keeps its relative accuracy when `1 − P` is tiny (20σ and 30σ: `1e-89`) and
    when `P` is tiny, and long edges (`10⁴ σ`) cost nothing."""
    a1, a2 = half
    v = rectangle(*map(jnp.asarray, (-a1, a1, -a2, a2)))
    ref = sum(np.log1p(-2 * scipy.stats.norm.sf(a)) if a > 1 else
              np.log(scipy.stats.norm.cdf(a) - scipy.stats.norm.cdf(-a)) for a in half)
    np.testing.assert_allclose(float(log_prob_in_region(v, jnp.eye(2))), ref, rtol=1e-11)


def test_intersection_of_two_convex_polygons():
    square = jnp.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    theta = np.linspace(0, 2 * np.pi, 7)[:-1]
    hexagon = jnp.asarray(np.stack([1.2 * np.cos(theta), 1.2 * np.sin(theta)], -1))
    both = jax.jit(intersect_polygons)(square, hexagon)
    assert both.shape == (4 + 2 * 6, 2)
    area = 0.5 * jnp.sum(both[:, 0] * jnp.roll(both[:, 1], -1)
                         - both[:, 1] * jnp.roll(both[:, 0], -1))
    xs = np.linspace(-1, 1, 1001)
    X, Y = np.meshgrid(xs, xs)
    pts = np.stack([X.ravel(), Y.ravel()], -1)
    inside_hex = np.all(pts @ _normals(np.asarray(hexagon)).T
                        <= _offsets(np.asarray(hexagon)) + 1e-12, axis=-1)
    np.testing.assert_allclose(float(area), inside_hex.mean() * 4.0, rtol=3e-3)
    empty = jax.jit(intersect_polygons)(square, hexagon + 10.0)
    assert float(log_prob_in_region(empty, jnp.eye(2))) < -700


def _hazard_quad(vertices, velocities, S, R, V):
    """The flux hazard by scipy's adaptive quadrature along each edge in the output's own
    coordinates (no whitening): `Σ_edges ∫ f_y E[(n·ẏ − v_n)⁺ | y] ds / P(y ∈ F)`, with
    `n·ẏ | y ~ N(nᵀ R S⁻¹ y, nᵀ (V − R S⁻¹ Rᵀ) n)` (the reference)."""
    S_inv = np.linalg.inv(S)
    c = 1 / (2 * np.pi * np.sqrt(np.linalg.det(S)))
    k = len(vertices)
    total = 0.0
    for i in range(k):
        a, b = vertices[i], vertices[(i + 1) % k]
        va, vb = velocities[i], velocities[(i + 1) % k]
        ell = np.linalg.norm(b - a)
        n = np.array([b[1] - a[1], a[0] - b[0]]) / ell
        s = np.sqrt(n @ (V - R @ S_inv @ R.T) @ n)

        def f(lam, a=a, b=b, va=va, vb=vb, n=n, s=s):
            y = a + lam * (b - a)
            m = n @ R @ S_inv @ y - n @ (va + lam * (vb - va))
            flux = s * scipy.stats.norm.pdf(m / s) + m * scipy.stats.norm.cdf(m / s)
            return c * np.exp(-0.5 * y @ S_inv @ y) * flux * ell

        total += scipy.integrate.quad(f, 0.0, 1.0, epsabs=0.0, epsrel=1e-13, limit=200)[0]
    return total / _prob_slices(vertices, S)


def _prob_slices(vertices, S):
    """`P(y ∈ F)` as one adaptive quadrature over `y₁` of the conditional law of `y₂` on each
    vertical slice, `∫ f(y₁) [Φ(b(y₁)) − Φ(a(y₁))] dy₁`, with the vertices as breakpoints."""
    sd1 = np.sqrt(S[0, 0])
    slope, sd2 = S[0, 1] / S[0, 0], np.sqrt(S[1, 1] - S[0, 1] ** 2 / S[0, 0])

    def f(x):
        lo, hi = (np.array(_slice_bounds(vertices, x)) - slope * x) / sd2
        inside = (scipy.stats.norm.sf(lo) - scipy.stats.norm.sf(hi) if lo > 0 else
                  scipy.stats.norm.cdf(hi) - scipy.stats.norm.cdf(lo))
        return scipy.stats.norm.pdf(x / sd1) / sd1 * inside

    xs = np.sort(vertices[:, 0])
    return sum(scipy.integrate.quad(f, a, b, epsabs=0.0, epsrel=1e-13, limit=200)[0]
               for a, b in zip(xs[:-1], xs[1:]))


@pytest.mark.parametrize("seed", range(8))
def test_hazard_of_random_moving_polygons_matches_adaptive_quadrature(seed):
    """The edge quadrature of the flux and of `P(y ∈ F)` (whitened edges, the conditional
    mean linear along each edge, one Gaussian per node) on random problems: a random joint
    law of `(y, ẏ)`, a random hexagon (stretched up to 8:1, turned, shifted off the mean,
    from 1σ to 5σ across) moving at random vertex velocities."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(4, 4))
    W = X @ X.T + 0.1 * np.eye(4)  # Var((y, ẏ))
    S, R, V = W[:2, :2], W[2:, :2], W[2:, 2:]
    theta = rng.uniform(0, 2 * np.pi) + np.linspace(0, 2 * np.pi, 7)[:-1]
    size = rng.uniform(1.0, 5.0) * np.sqrt(np.trace(S) / 2)
    stretch = rng.uniform(1.0, 8.0)
    vertices = np.stack([stretch * np.cos(theta), np.sin(theta)], -1) * size / stretch ** 0.5
    turn = rng.uniform(0, np.pi)
    rot = np.array([[np.cos(turn), np.sin(turn)], [-np.sin(turn), np.cos(turn)]])
    vertices = vertices @ rot + rng.uniform(-0.3, 0.3, 2) * size
    velocities = rng.normal(size=(6, 2))
    h = region_hazard(RegionHazard(), *map(jnp.asarray, (vertices, velocities, S, R, V)))
    np.testing.assert_allclose(float(h), _hazard_quad(vertices, velocities, S, R, V),
                               rtol=1e-12)


def _normals(v):
    e = np.roll(v, -1, axis=0) - v
    return np.stack([e[:, 1], -e[:, 0]], -1) / np.linalg.norm(e, axis=-1)[:, None]


def _offsets(v):
    return np.sum(_normals(v) * v, axis=-1)


# --------------------------------------------------------------------------------------
# Gradients, jit, vmap, float32
# --------------------------------------------------------------------------------------


class ScaledHexagon(eqx.Module):
    """A hexagon `scale(t) · (a cos θ, b sin θ) + c t` narrowing and drifting in time."""

    a: jax.Array
    b: jax.Array
    drift: jax.Array

    def __call__(self, t):
        theta = jnp.linspace(0, 2 * jnp.pi, 7)[:-1]
        shrink = 1.0 - 0.03 * t
        return jnp.stack([self.a * shrink * jnp.cos(theta) + self.drift * t,
                          self.b * shrink * jnp.sin(theta)], -1)


def coupled_plant(k):
    A = np.block([[A1, np.zeros((2, 2))], [np.zeros((2, 2)), A2]])
    A = jnp.asarray(A).at[3, 0].set(k)  # channel 1 drives channel 2
    return fxjax.LinearSystem(A, np.block([[G1, np.zeros((2, 1))], [np.zeros((2, 1)), G2]]),
                              C2)


def test_gradient_in_vertices_and_plant_matches_central_differences():
    ts = jnp.array([4.0, 8.0])

    def log_rel(p):
        region = fxjax.ConvexPolygon(ScaledHexagon(p[0], p[1], p[2]))
        sol = fxjax.first_excursion(coupled_plant(p[3]), region, 0.0, 8.0, ts=ts, **TIGHT)
        return sol.log_reliability[-1]

    p0 = jnp.array([1.6, 1.2, 0.05, 0.4])
    f = jax.jit(log_rel)
    grad = jax.jit(jax.grad(log_rel))(p0)
    eps = 1e-5
    fd = np.array([(f(p0.at[i].add(eps)) - f(p0.at[i].add(-eps))) / (2 * eps)
                   for i in range(4)])
    assert np.all(np.abs(fd) > 1e-3)
    np.testing.assert_allclose(grad, fd, rtol=1e-5)


@pytest.mark.parametrize("engine", ["quadrature", pytest.param("joint", marks=pytest.mark.slow)])
def test_gradient_in_switch_on_and_break_times_matches_central_differences(engine):
    """`t_on` and a `PiecewiseRegion` break as differentiable times (the jump factors move
    with them, and the panels or steps end on them)."""
    before = rectangle(*map(jnp.asarray, (-1.6, 1.6, -1.4, 1.4)))
    after = rectangle(*map(jnp.asarray, (-1.1, 1.3, -1.2, 1.0)))
    ts = jnp.array([5.0, 9.0])

    def log_rel(times):
        region = fxjax.PiecewiseRegion(times[0], [before, after], t_on=times[1])
        sol = fxjax.first_excursion(coupled_plant(0.4), region, 0.0, 9.0, ts=ts, engine=engine,
                                    **TIGHT)
        return jnp.sum(sol.log_reliability)

    x0 = jnp.array([6.0, 3.0])
    grad = jax.jit(jax.grad(log_rel))(x0)
    f = jax.jit(log_rel)
    eps = 1e-5
    fd = np.array([(f(x0.at[i].add(eps)) - f(x0.at[i].add(-eps))) / (2 * eps)
                   for i in range(2)])
    assert np.all(np.abs(fd) > 1e-3)
    np.testing.assert_allclose(grad, fd, rtol=1e-5)


def test_vmap_over_regions_and_float32():
    def p_hit(a, dtype=jnp.float64):
        region = fxjax.ConvexPolygon(ScaledHexagon(a, jnp.asarray(1.2, dtype),
                                                   jnp.asarray(0.0, dtype)))
        system = coupled_plant(0.4)
        system = jax.tree.map(lambda x: x.astype(dtype) if eqx.is_inexact_array(x) else x,
                              system)
        return fxjax.first_excursion(system, region, 0.0, 8.0, ts=jnp.array([8.0], dtype)
                                     ).p_hit[-1]

    scales = jnp.array([1.4, 1.8])
    batched = jax.jit(jax.vmap(p_hit))(scales)
    single = jnp.stack([p_hit(a) for a in scales])
    np.testing.assert_allclose(batched, single, rtol=1e-12)
    assert float(batched[0]) > float(batched[1]) > 0.01  # wider is safer
    p32 = p_hit(jnp.asarray(1.4, jnp.float32), jnp.float32)
    assert p32.dtype == jnp.float32
    np.testing.assert_allclose(float(p32), float(single[0]), rtol=1e-4)


def test_gradient_from_rest_and_at_a_vertex_on_the_origin_is_finite():
    """Σ(t0) = 0 (a singular output covariance) and a polygon that later passes over the
    origin: values and gradients stay finite (double-where throughout)."""
    def log_rel(drift):
        region = fxjax.ConvexPolygon(ScaledHexagon(jnp.asarray(1.5), jnp.asarray(1.0), drift))
        sol = fxjax.first_excursion(coupled_plant(0.4), region, 0.0, 8.0,
                                    ts=jnp.array([0.0, 8.0]))
        return jnp.sum(sol.log_reliability)

    value, grad = jax.value_and_grad(log_rel)(jnp.asarray(0.3))  # leaves the origin behind
    assert np.isfinite(float(value)) and np.isfinite(float(grad))
    assert float(grad) < 0  # drifting away from the mean costs survival
    v = jnp.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])  # the origin at a vertex
    g = jax.grad(lambda v: log_prob_in_region(v, jnp.array([[1.0, 0.2], [0.2, 0.5]])))(v)
    assert np.all(np.isfinite(np.asarray(g)))
    g = jax.grad(lambda s: log_prob_in_region(v + 0.1, s * jnp.eye(2)))(0.0)
    assert np.isfinite(float(g))


# --------------------------------------------------------------------------------------
# The quadrature engine (the default for a time-invariant plant)
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["narrowing_hexagon", "switch_on_and_jump"])
def test_quadrature_engine_matches_the_joint_engine(name):
    """At its defaults (`atol + rtol · P_hit` = 1e-10 + 1e-7 P_hit) against the joint solve
    at rtol 1e-11: a moving polygon, and a switch-on plus a jump (panel ends at both)."""
    case = CASES[name]()
    args = (case["system"], case["region"], 0.0, case["t1"])
    quad = fxjax.first_excursion(*args, ts=case["ts"], cov0=case["cov0"])
    joint = fxjax.first_excursion(*args, ts=case["ts"], cov0=case["cov0"], engine="joint",
                                  rtol=1e-11, atol=1e-14)
    assert "quadrature_panels" in quad.stats and "quadrature_panels" not in joint.stats
    p, ref = np.asarray(quad.p_hit), np.asarray(joint.p_hit)
    assert ref[-1] > 0.1
    assert np.all(np.abs(p - ref) <= 1e-10 + 1e-7 * ref)
    assert np.all(np.asarray(quad.stats["error_estimate"]) <= 1e-10 + 1e-7 * p)


def test_time_varying_plant_joint_by_default_and_quadrature_with_the_covariance_ode():
    """A time-varying plant: `"auto"` is the joint engine; `engine="quadrature"` takes `Σ`
    from one ODE solve at its nodes and agrees with a tight joint solve."""
    case = CASES["narrowing_hexagon"]()
    A0 = jnp.asarray(case["system"].A.value)
    system = fxjax.LinearSystem(lambda t: A0.at[1, 0].add(-0.02 * t),
                                case["system"].G.value, case["system"].C)
    args = (system, case["region"], 0.0, case["t1"])
    auto = fxjax.first_excursion(*args, ts=case["ts"])
    quad = fxjax.first_excursion(*args, ts=case["ts"], engine="quadrature")
    joint = fxjax.first_excursion(*args, ts=case["ts"], engine="joint", rtol=1e-11, atol=1e-14)
    assert "quadrature_panels" not in auto.stats and "quadrature_panels" in quad.stats
    ref = np.asarray(joint.p_hit)
    assert ref[-1] > 0.1
    assert np.all(np.abs(np.asarray(quad.p_hit) - ref) <= 1e-10 + 1e-7 * ref)
    np.testing.assert_allclose(auto.p_hit, ref, rtol=1e-6, atol=1e-9)


def test_quadrature_error_control_refines_concretely_and_reports_under_jit():
    """A grid too coarse for the tolerance: on concrete inputs the engine refines until its
    estimate meets it; under `jit` (traced vertices) `throw=False` returns
    `RESULTS.quadrature_tolerance_not_met` and `throw=True` raises."""
    case = CASES["narrowing_hexagon"]()
    system, t1, ts = case["system"], case["t1"], case["ts"]
    coarse = dict(num_panels=2, nodes_per_panel=2, rtol=1e-9, atol=1e-12)
    sol = fxjax.first_excursion(system, case["region"], 0.0, t1, ts=ts, **coarse)
    assert int(sol.stats["quadrature_panels"]) > 2 and sol.result == fxjax.RESULTS.successful
    ref = fxjax.first_excursion(system, case["region"], 0.0, t1, ts=ts, engine="joint",
                                rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(sol.p_hit, ref.p_hit, rtol=1e-7, atol=1e-11)

    def solve(a, throw):
        region = fxjax.ConvexPolygon(NarrowingHexagon(a, jnp.asarray(1.7), jnp.asarray(0.03),
                                                      jnp.asarray(0.04)))
        return fxjax.first_excursion(system, region, 0.0, t1, ts=ts, throw=throw, **coarse)

    out = jax.jit(lambda a: solve(a, False))(jnp.asarray(2.2))
    assert out.result == fxjax.RESULTS.quadrature_tolerance_not_met
    with pytest.raises(Exception, match="error estimate"):
        jax.block_until_ready(jax.jit(lambda a: solve(a, True).p_hit)(jnp.asarray(2.2)))


def test_batch_of_regions_matches_single_joint_solves():
    """`first_excursion_batch(system, region_fn, params)`: hexagons sharing one `Σ`, and
    regions whose switch-on and break times are parameters (each candidate's own panel
    ends), candidate by candidate against the joint engine."""
    case = CASES["narrowing_hexagon"]()
    system, t1, ts = case["system"], case["t1"], case["ts"]

    def hexagon(p):
        return fxjax.ConvexPolygon(NarrowingHexagon(p[0], p[1], p[2], p[3]))

    def jumping(p):
        return fxjax.PiecewiseRegion(p[0], [rectangle(*map(jnp.asarray, (-1.6, 1.6, -1.4, 1.4))),
                                            rectangle(*map(jnp.asarray, (-1.1, 1.3, -1.2, 1.0)))],
                                     t_on=p[1])

    for fn, params in ((hexagon, jnp.array([[2.2, 1.7, 0.03, 0.04], [1.9, 2.0, 0.0, -0.05]])),
                       (jumping, jnp.array([[6.0, 2.0], [5.3, 1.1], [8.2, 0.4]]))):
        batch = fxjax.first_excursion_batch(system, fn, params, 0.0, t1, ts=ts)
        assert batch.p_hit.shape == (params.shape[0], ts.shape[0])
        assert batch.cov_y.shape == (params.shape[0], ts.shape[0], 2, 2)
        for i in range(params.shape[0]):
            ref = fxjax.first_excursion(system, fn(params[i]), 0.0, t1, ts=ts, engine="joint",
                                        rtol=1e-11, atol=1e-14)
            assert float(ref.p_hit[-1]) > 0.05
            np.testing.assert_allclose(batch.p_hit[i], ref.p_hit, rtol=1e-7, atol=1e-10)
    with pytest.raises(TypeError, match="region"):
        fxjax.first_excursion_batch(system, lambda p: fxjax.Corridor(-p, p), jnp.ones(2), 0.0,
                                    t1, ts=ts)

    # Gradients through the batch (traced parameters: the 8-panel grid, no refinement).
    def total(params):
        return jnp.sum(fxjax.first_excursion_batch(system, hexagon, params, 0.0, t1,
                                                   ts=ts).log_reliability[:, -1])

    params = jnp.array([[2.2, 1.7, 0.03, 0.04], [1.9, 2.0, 0.0, -0.05]])
    grad = jax.jit(jax.grad(total))(params)
    f = jax.jit(total)
    eps = 1e-5
    for i, j in ((0, 0), (1, 1), (0, 3)):
        fd = (f(params.at[i, j].add(eps)) - f(params.at[i, j].add(-eps))) / (2 * eps)
        assert abs(float(fd)) > 1e-3
        np.testing.assert_allclose(grad[i, j], fd, rtol=1e-5)


# --------------------------------------------------------------------------------------
# Monte Carlo (the four cases at >= 1e5 paths are in benchmarks/region.py)
# --------------------------------------------------------------------------------------

MC_PATHS = 4000


def _within(model, mc, stderr, *, rel=0.1, num_se=4.0):
    """The acceptance criterion where `1e-3 <= P_hit <= 0.5`: `|model - MC| <= 4 SE + 10 %`."""
    model, mc, stderr = map(np.asarray, (model, mc, stderr))
    judged = (mc >= 1e-3) & (mc <= 0.5)
    ok = np.abs(model - mc) <= num_se * stderr + rel * mc
    return judged, ok


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CASES))
def test_region_solve_agrees_with_monte_carlo(name):
    """The four cases of `tests/region_cases.py` (rotated rectangle with correlated channels,
    a narrowing drifting hexagon, switch-on plus a jump, a square with two equal channels)
    within 4 SE + 10 % of Monte Carlo (4000 paths here: SE <= 0.008; the model error measured
    at 1e5 paths is below 7 %, benchmarks/results/region.md)."""
    case = CASES[name]()
    args = (case["system"], case["region"], 0.0, case["t1"])
    sol = fxjax.first_excursion(*args, ts=case["ts"], cov0=case["cov0"])
    mc = fxjax.monte_carlo(*args, ts=case["ts"], cov0=case["cov0"], num_paths=MC_PATHS,
                           key=jax.random.key(3))
    judged, ok = _within(sol.p_hit, mc.p_hit, mc.stderr)
    assert judged.sum() >= 3, (np.asarray(mc.p_hit), "too few times in the judged range")
    assert np.all(ok[judged]), (np.asarray(sol.p_hit), np.asarray(mc.p_hit))
    assert mc.mean_y.shape == (case["ts"].shape[0], 2)


def test_the_worst_single_channel_is_clearly_wrong_where_the_region_is_right():
    """Two equal independent channels in a square: the worst 1-D corridor sees about half of
    the excursions (below 65 % of P_hit) and fails the criterion wherever `P_hit >= 0.05`;
    the region solve passes."""
    case = CASES["square_two_equal_channels"]()
    args = (case["system"], case["region"], 0.0, case["t1"])
    sol = fxjax.first_excursion(*args, ts=case["ts"])
    mc = fxjax.monte_carlo(*args, ts=case["ts"], num_paths=MC_PATHS, key=jax.random.key(4))
    one_d = np.max([fxjax.first_excursion(s, c, 0.0, case["t1"], ts=case["ts"],
                                          method="rice").p_hit for s, c in case["one_d"]], 0)
    judged, ok = _within(sol.p_hit, mc.p_hit, mc.stderr)
    judged_1d, ok_1d = _within(one_d, mc.p_hit, mc.stderr)
    assert judged.sum() >= 4 and np.all(ok[judged])
    clear = judged_1d & (np.asarray(mc.p_hit) >= 0.05)  # where 4 SE is well below 10 %
    assert clear.sum() >= 4 and not np.any(ok_1d[clear])
    assert np.all(one_d[clear] < 0.65 * np.asarray(mc.p_hit)[clear])


def test_monte_carlo_grid_bias_is_below_the_standard_error_when_the_step_is_halved():
    """Paired: the same paths tested on the default grid and on it with every step halved
    (`grid_bias`); the Hermite test changes `P_hit` by less than one SE of the estimate. The
    grid-only test on the same paths at a
    coarse step misses excursions (a real difference)."""
    case = CASES["narrowing_hexagon"]()
    args = (case["system"], case["region"], 0.0, case["t1"])
    b = grid_bias(*args, ts=case["ts"], num_paths=MC_PATHS, key=jax.random.key(5))
    assert np.all(np.abs(np.asarray(b["bias"])) <= np.asarray(b["fine"].stderr))
    coarse = dict(ts=case["ts"], num_paths=MC_PATHS, key=jax.random.key(5), dt=0.4)
    hermite = fxjax.monte_carlo(*args, **coarse)
    grid = fxjax.monte_carlo(*args, crossing="grid", **coarse)
    assert np.all(np.asarray(grid.num_hits) <= np.asarray(hermite.num_hits))
    assert int(hermite.num_hits[-1] - grid.num_hits[-1]) > 0.03 * int(hermite.num_hits[-1])


# --------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------

SQUARE = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])


@pytest.mark.parametrize("vertices, message", [
    (SQUARE[::-1], "counter-clockwise"),
    (np.array([[-1.0, -1.0], [1.0, -1.0], [0.0, -0.5], [1.0, 1.0], [-1.0, 1.0]]), "convex"),
    (np.array([[np.cos(a), np.sin(a)] for a in np.arange(5) * 4 * np.pi / 5]), "convex"),
    (SQUARE[:2], "at least 3"),
    (SQUARE + 2.0, "origin"),
    (np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, -1.0], [-1.0, 1.0]]), "distinct"),
    (np.ones((4, 3)), "(k, 2)"),
])
def test_bad_polygons_are_refused(vertices, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        fxjax.ConvexPolygon(vertices)


def test_traced_bad_polygons_raise_inside_jit():
    def p_hit(v):
        return fxjax.first_excursion(INDEPENDENT, fxjax.ConvexPolygon(v), 0.0, 1.0,
                                     ts=jnp.array([1.0])).p_hit

    f = jax.jit(p_hit)
    with pytest.raises(Exception, match="counter-clockwise"):
        jax.block_until_ready(f(jnp.asarray(SQUARE[::-1])))
    with pytest.raises(Exception, match="origin"):
        jax.block_until_ready(f(jnp.asarray(SQUARE + 2.0)))


def test_a_moving_polygon_without_the_origin_at_t_on_is_refused():
    region = fxjax.ConvexPolygon(lambda t: jnp.asarray(SQUARE) + t, t_on=1.5)
    with pytest.raises(Exception, match="origin"):
        jax.block_until_ready(fxjax.first_excursion(INDEPENDENT, region, 0.0, 2.0,
                                                    ts=jnp.array([2.0])).p_hit)


def test_outputs_and_sets_must_match():
    with pytest.raises(ValueError, match="two-channel"):
        fxjax.first_excursion(CHANNEL1, fxjax.ConvexPolygon(SQUARE), 0.0, 1.0, ts=[1.0])
    with pytest.raises(ValueError, match="region"):
        fxjax.first_excursion(INDEPENDENT, fxjax.Corridor(-1.0, 1.0), 0.0, 1.0, ts=[1.0])
    with pytest.raises(ValueError, match="region"):
        fxjax.monte_carlo(INDEPENDENT, fxjax.Corridor(-1.0, 1.0), 0.0, 1.0, ts=[1.0],
                          num_paths=10, key=jax.random.key(0))
    with pytest.raises(ValueError, match="region"):
        fxjax.importance_sampling(INDEPENDENT, fxjax.Corridor(-1.0, 1.0), 0.0, 1.0, ts=[1.0],
                                  num_paths=10, key=jax.random.key(0))
    with pytest.raises(ValueError, match="C @ G = 0"):
        fxjax.LinearSystem(INDEPENDENT.A.value, INDEPENDENT.G.value,
                           np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]))
    with pytest.raises(ValueError, match="shape"):
        fxjax.LinearSystem(np.eye(4), np.zeros((4, 1)), np.ones((3, 4)))
    with pytest.raises(ValueError, match="rice"):
        fxjax.first_excursion(INDEPENDENT, fxjax.ConvexPolygon(SQUARE), 0.0, 1.0, ts=[1.0],
                              method="depletion")
    with pytest.raises(ValueError, match="breaks"):
        fxjax.PiecewiseRegion([2.0, 1.0], [SQUARE, SQUARE, SQUARE])
    with pytest.raises(ValueError, match="t_on"):
        fxjax.PiecewiseRegion(1.0, [fxjax.ConvexPolygon(SQUARE, t_on=0.5), SQUARE])
