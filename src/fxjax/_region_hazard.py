"""The hazard of a two-channel output `y ∈ R²` leaving a convex polygon `F(t)`, and
`P(y ∈ F)` for `y ~ N(0, S)` (the derivation is in `docs/regions.md`).

The survivors are `N(0, S)` truncated to `F` (the paper's Remark 2, in two channels), so
`P_a' = −h P_a` with

    h = Σ_edges ∫_edge f_y(y) E[(n·ẏ − v_n(y))⁺ | y] ds / P(y ∈ F),

`n` the edge's outward normal and `v_n` its normal speed (linear along the edge: it moves
with its vertices). `(y, ẏ)` are jointly Gaussian (`ẏ = C A x` because `C G = 0`):
`S = C Σ Cᵀ`, `R = Cov(ẏ, y) = C A Σ Cᵀ`, `V = Var(ẏ) = C A Σ Aᵀ Cᵀ`, so
`n·ẏ | y ~ N(nᵀ R S⁻¹ y, nᵀ (V − R S⁻¹ Rᵀ) n)` and `E[(Z − v)⁺]` is
`s φ(m/s) + m Φ(m/s)`, `m = μ − v` (`fxjax._gaussian.expected_positive_part`;
along an edge `weighted_expected_positive_part`, with the Gaussian's weight).

Everything is computed in whitened coordinates `z = L⁻¹ y`, `S = L Lᵀ` (a 2×2 Cholesky
factor written out), where the polygon stays convex and `yᵀ S⁻¹ y = |z|²`. On an edge's line
`z = d n + u t`, with `d` the signed distance of the origin from the line (positive inside)
and `u` the coordinate along it from the foot of the perpendicular, so `|z|² = d² + u²`.
Both the flux and the probability are then integrals in `u` of a Gaussian `e^{−u²/2}` times a
smooth function: each edge's is taken by Gauss-Legendre on `[u_a, u_b] ∩ [−U, U]` (`U = 9`:
beyond it `e^{−u²/2} < 3·10⁻¹⁸`), split into equal panels, and the part of `P` beyond `U` in
closed form. These node sums are the whole cost of a solve (edges × edge nodes at every time
node), so each node costs one `e^{−u²/2}`, shared by both integrals, the flux's `erfc` and
one more exponential, and one division: the conditional mean and the normal speed are linear
in `u`, and each edge needs only one of the two integrals of `P` (`_log_prob`).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._gaussian import max_exponent, variance_floor, weighted_expected_positive_part
from ._region import intersect_polygons

# Half-width, in whitened units along an edge, beyond which the Gaussian is dropped.
EDGE_CUTOFF = 9.0
_LOG_2PI = float(np.log(2 * np.pi))
# `log(f_y ds / du)` is clipped here (a finite scale where `S` is barely regular and `P`
# underflows at once; any real case is far below it).
_MAX_LOG_SCALE = 700.0


class RegionHazard(eqx.Module):
    """The flux hazard of a two-channel output leaving a moving convex polygon: the exact
    Rice/Belyaev flux (`method="rice"`) under the truncated-Gaussian assumption.

    **Arguments:**

    - `num_panels`, `nodes_per_panel`: Gauss-Legendre panels along each edge's Gaussian
      window (default 2 of 20: relative error below 3e-13 in each edge's flux and
      probability, for any edge: measured against adaptive quadrature on windows of full
      width, the worst case).
    """

    num_panels: int = eqx.field(static=True, default=2)
    nodes_per_panel: int = eqx.field(static=True, default=20)

    def __check_init__(self):
        if not (isinstance(self.num_panels, int) and self.num_panels >= 1):
            raise ValueError(f"`num_panels` must be a positive int, got {self.num_panels!r}")
        if not (isinstance(self.nodes_per_panel, int) and 1 <= self.nodes_per_panel <= 64):
            raise ValueError("`nodes_per_panel` must be an int in [1, 64], got "
                             f"{self.nodes_per_panel!r}")

    def rule(self, dtype):
        """`(x, w)`: the composite rule on `[0, 1]`, `(num_panels · nodes_per_panel,)`."""
        x, w = np.polynomial.legendre.leggauss(self.nodes_per_panel)
        p = self.num_panels
        x = ((x[None, :] + 1) / 2 + np.arange(p)[:, None]) / p
        w = np.broadcast_to(w / (2 * p), (p, self.nodes_per_panel))
        return jnp.asarray(x.ravel(), dtype), jnp.asarray(w.ravel(), dtype)


def resolve_region_hazard(method) -> RegionHazard:
    """`"rice"` or a `RegionHazard`; anything else is refused (the `"paper"` hazard and the
    low-damping corrections are for a scalar output)."""
    if isinstance(method, RegionHazard):
        return method
    if method == "rice":
        return RegionHazard()
    raise ValueError(f"a region's hazard is the flux `method='rice'` (or a RegionHazard), got "
                     f"{method!r}; the other methods are for a scalar output and a corridor")


class _Whitened(eqx.Module):
    """`S = L Lᵀ` (2×2, by hand: no LAPACK) and whether `S` is (numerically) singular."""

    l11: Array
    l21: Array
    l22: Array
    degenerate: Array

    @classmethod
    def of(cls, S):
        dtype = S.dtype
        floor = variance_floor(dtype)
        s11 = S[0, 0]
        s12 = 0.5 * (S[0, 1] + S[1, 0])
        s22 = S[1, 1]
        ok1 = s11 > floor
        l11 = jnp.sqrt(jnp.where(ok1, s11, 1.0))
        l21 = jnp.where(ok1, s12 / l11, 0.0)
        r = s22 - l21 * l21
        ok2 = ok1 & (r > floor) & (r > 1e3 * float(np.finfo(dtype).eps) * s22)
        l22 = jnp.sqrt(jnp.where(ok2, r, 1.0))
        return cls(l11, l21, jnp.where(ok2, l22, 1.0), ~ok2)

    def solve(self, y):
        """`L⁻¹ y` for `y (..., 2)`."""
        z0 = y[..., 0] / self.l11
        z1 = (y[..., 1] - self.l21 * z0) / self.l22
        return jnp.stack([z0, z1], axis=-1)

    def solve_transpose(self, y):
        """`L⁻ᵀ y` for `y (..., 2)`."""
        x1 = y[..., 1] / self.l22
        x0 = (y[..., 0] - self.l21 * x1) / self.l11
        return jnp.stack([x0, x1], axis=-1)

    @property
    def log_det(self):
        """`log det L = ½ log det S`."""
        return jnp.log(self.l11) + jnp.log(self.l22)


class _Edges(eqx.Module):
    """Each edge in whitened coordinates and its quadrature window. A point of the edge's
    line is `z = d n + u t` (`t` the unit tangent, `n` the outward unit normal), so
    `|z|² = d² + u²` and the Gaussian factors into `e^{−d²/2}` per edge and `e^{−u²/2}` per
    node; the nodes are `lo + width · x` for the rule's `x` on `[0, 1]`."""

    ok: Array  # (k,) a real edge (not a repeated vertex)
    d: Array  # (k,) signed distance of the origin from the edge's line (> 0 inside)
    u_a: Array  # (k,) the along-edge coordinates of its ends
    u_b: Array
    length: Array  # (k,) |z_b − z_a|
    normal: Array  # (k, 2) n
    tangent: Array  # (k, 2) t
    lo: Array  # (k,) the window [u_a, u_b] ∩ [−U, U]: its start and width
    width: Array
    far: Array  # (k,) d² so large that the edge carries no probability


def _edges(z) -> _Edges:
    dtype = z.dtype
    e = jnp.roll(z, -1, axis=0) - z
    length2 = jnp.sum(e * e, axis=-1)
    ok = length2 > float(np.finfo(dtype).tiny) ** 0.5
    length = jnp.sqrt(jnp.where(ok, length2, 1.0))
    t = e / length[:, None]
    n = jnp.stack([t[:, 1], -t[:, 0]], axis=-1)
    d = jnp.sum(n * z, axis=-1)
    far = d * d > max_exponent(dtype)
    d = jnp.where(ok, d, 1.0)
    u_a = jnp.sum(t * z, axis=-1)
    u_b = u_a + length
    lo = jnp.clip(u_a, -EDGE_CUTOFF, EDGE_CUTOFF)
    hi = jnp.clip(u_b, -EDGE_CUTOFF, EDGE_CUTOFF)
    return _Edges(ok, d, u_a, u_b, length, n, t, lo, hi - lo, far)


# Where the origin is at least this far from an edge's line, the edge's probability is taken
# from its complement `Q_edge` (see `_log_prob`).
_Q_DIRECT_FROM = 4.0


def _edge_integrals(edges: _Edges, hazard: RegionHazard, flux=None):
    """Per edge `(k,)`, over its window: `∫ e^{−ρ/2}/ρ du` (`ρ = d² + u²`) where
    `d ≥ _Q_DIRECT_FROM`, `∫ g(ρ) du` elsewhere (the one integral `_log_prob` needs of each
    edge), and, given `flux(u, e^{−u²/2}) (k, nodes)`, `∫ flux du`."""
    dtype = edges.d.dtype
    x, wx = hazard.rule(dtype)
    d = edges.d[:, None]
    u = edges.lo[:, None] + edges.width[:, None] * x
    gauss_u = jnp.exp(-0.5 * u * u)
    rho = d * d + u * u
    gauss = jnp.exp(-0.5 * d * d) * gauss_u  # e^{−ρ/2}
    g, inv_rho = _g(rho, gauss)
    parts = [jnp.where(d >= _Q_DIRECT_FROM, gauss * inv_rho, g)]
    if flux is not None:
        parts.append(flux(u, gauss_u))
    return tuple(edges.width * (part @ wx) for part in parts)


# `g(ρ) = (1 − e^{−ρ/2})/ρ = Σ_j (−ρ/2)^j / (2 (j+1)!)` below `_G_SERIES_BELOW`, where
# `1 − e^{−ρ/2}` would lose digits: eight terms leave a relative error below 1e-16 there.
_G_SERIES_BELOW = 0.05
_G_SERIES = tuple((-0.5) ** j / (2.0 * float(np.prod(np.arange(1, j + 2)))) for j in range(8))


def _g(rho, e):
    """`(g(ρ), 1/ρ)` from `ρ` and `e = e^{−ρ/2}`: `g = (1 − e)/ρ`, entire in `ρ` (`½ − ρ/8 + …`
    near 0, by its series), and `1/ρ` (1 where `ρ` is small: only used where it is not)."""
    small = rho < _G_SERIES_BELOW
    inv_rho = 1.0 / jnp.where(small, 1.0, rho)
    series = _G_SERIES[-1]
    for c in reversed(_G_SERIES[:-1]):
        series = series * rho + c
    return jnp.where(small, series, (1.0 - e) * inv_rho), inv_rho


def _log_prob(edges: _Edges, integral, dtype):
    """`log P(z ∈ F)` for `z ~ N(0, I)` from the whitened edges and their integrals
    (`_edge_integrals`).

    Each edge adds the (signed) mass of the triangle `(0, z_a, z_b)`: in polar coordinates
    `(1/2π) ∫ (1 − e^{−r²/2}) dθ` over the angle it subtends, and with `dθ = d du/(d² + u²)`,
    `r² = d² + u²`, the integral `(d/2π) ∫ g(d² + u²) du`, `g(ρ) = (1 − e^{−ρ/2})/ρ` (smooth,
    bounded by ½: no peak when the origin nears the edge). Beyond `|u| = U`, `g = 1/ρ` to
    rounding and the integral is an arctangent. Where the origin is inside and `P > ½`,
    `log P = log1p(−Q)` with `Q = Σ (1/2π) ∫ e^{−r²/2} dθ`, so tiny `1 − P` keep their
    relative accuracy. Each edge needs one of the two integrals: `Q_edge` directly where
    `d ≥ 4` (the poles of `1/(d² + u²)` at `±i d` are then far enough from the window for the
    rule), and `P_edge = Δθ/2π − Q_edge` from it; below, `P_edge` by `g` and
    `Q_edge = Δθ/2π − P_edge` (`Q_edge ≥ ~1e-4`, so the difference is exact to rounding)."""
    d = edges.d
    direct = d >= _Q_DIRECT_FROM
    U = EDGE_CUTOFF
    # Outer parts in closed form: ∫_a^b d/(d² + u²) du = atan(d/a) − atan(d/b)
    # = atan(d (b − a) / (a b + d²)) for a, b on one side of 0 (then a b > 0: no wrap), over
    # the parts of [u_a, u_b] beyond U and below −U (an edge far along its line, e.g. the tip
    # of a long thin polygon, lies wholly in one of them).
    hi_a = jnp.maximum(edges.u_a, U)
    hi_b = jnp.maximum(edges.u_b, U)
    lo_a = jnp.minimum(edges.u_a, -U)
    lo_b = jnp.minimum(edges.u_b, -U)
    outer = (jnp.arctan(d * (hi_b - hi_a) / (hi_a * hi_b + d * d))
             + jnp.arctan(d * (lo_b - lo_a) / (lo_a * lo_b + d * d)))
    # The angle the edge subtends, atan(u_b/d) − atan(u_a/d) ∈ (0, π) for d > 0 (only used
    # with the origin inside).
    d_pos = jnp.where(d > 0, d, 1.0)
    angle = jnp.arctan2(d_pos * edges.length, d_pos * d_pos + edges.u_a * edges.u_b)
    q_direct = d * integral / (2 * np.pi)
    p_edge = jnp.where(direct, angle / (2 * np.pi) - q_direct,
                       (d * integral + outer) / (2 * np.pi))
    p_edge = jnp.where(edges.ok, p_edge, 0.0)
    p = jnp.sum(p_edge)
    q_edge = jnp.where(direct, q_direct, angle / (2 * np.pi) - p_edge)
    q = jnp.sum(jnp.where(edges.ok, q_edge, 0.0))
    inside = jnp.all(~edges.ok | (d > 0))
    use_q = inside & (p > 0.5)
    tiny = float(np.finfo(dtype).tiny)
    log_tiny = float(np.log(tiny))  # a Python float: weakly typed, keeps float32 float32
    log_p = jnp.log(jnp.where(use_q | (p <= tiny), 1.0, p))
    log_1mq = jnp.log1p(-jnp.where(use_q, jnp.minimum(q, 0.5), 0.0))
    return jnp.maximum(jnp.where(use_q, log_1mq, jnp.where(p > tiny, log_p, log_tiny)),
                       log_tiny)


def log_prob_in_region(vertices: Float[Array, "k 2"], S: Float[Array, "2 2"],
                       hazard: RegionHazard | None = None) -> Float[Array, ""]:
    """`log P(y ∈ F)` for `y ~ N(0, S)` and the convex counter-clockwise polygon `vertices`
    (repeated vertices allowed). A singular `S` (the start from rest) gives `0` where the
    origin is inside and `log(tiny)` elsewhere."""
    hazard = RegionHazard() if hazard is None else hazard
    dtype = S.dtype
    vertices = vertices.astype(dtype)
    white = _Whitened.of(S)
    edges = _edges(white.solve(vertices))
    log_p = _log_prob(edges, _edge_integrals(edges, hazard)[0], dtype)
    cross = vertices[:, 0] * jnp.roll(vertices[:, 1], -1) - vertices[:, 1] * jnp.roll(
        vertices[:, 0], -1)
    inside = jnp.all(cross >= 0) & jnp.any(cross > 0)
    log_p_rest = jnp.where(inside, 0.0, float(np.log(np.finfo(dtype).tiny)))
    return jnp.where(white.degenerate, log_p_rest, log_p)


def region_hazard(hazard: RegionHazard, vertices: Float[Array, "k 2"],
                  velocities: Float[Array, "k 2"], S: Float[Array, "2 2"],
                  R: Float[Array, "2 2"], V: Float[Array, "2 2"]) -> Float[Array, ""]:
    """`h = Σ_edges ∫ f_y E[(n·ẏ − v_n)⁺ | y] ds / P(y ∈ F)` for the polygon `vertices`
    moving at `velocities`, from `S = Var(y)`, `R = Cov(ẏ, y)`, `V = Var(ẏ)` (all 2×2).
    0 for a singular `S`."""
    dtype = S.dtype
    white = _Whitened.of(S)
    z = white.solve(vertices)
    edges = _edges(z)
    # y-space edge geometry: outward normal n and length ℓ; ds = (ℓ / ℓ_z) du.
    e = jnp.roll(vertices, -1, axis=0) - vertices
    ell2 = jnp.sum(e * e, axis=-1)
    ok = edges.ok & (ell2 > 0)
    ell = jnp.sqrt(jnp.where(ok, ell2, 1.0))
    n = jnp.stack([e[:, 1], -e[:, 0]], axis=-1) / ell[:, None]
    # Conditional law of n·ẏ given y on the edge: mean r_n · z, variance nᵀVn − |r_n|²,
    # with r_n = L⁻¹ Rᵀ n (so that nᵀ R S⁻¹ y = r_n · L⁻¹ y).
    # (2×2 products written out: batched over the nodes, a `dot` costs more than its flops.)
    n1, n2 = n[:, 0], n[:, 1]
    r_n = white.solve(jnp.stack([n1 * R[0, 0] + n2 * R[1, 0], n1 * R[0, 1] + n2 * R[1, 1]],
                                axis=-1))  # L⁻¹ Rᵀ n
    n_V_n = n1 * n1 * V[0, 0] + n1 * n2 * (V[0, 1] + V[1, 0]) + n2 * n2 * V[1, 1]
    var_c = jnp.maximum(n_V_n - jnp.sum(r_n * r_n, -1), 0.0)
    # Along the edge both the conditional mean (at z = d n_z + u t_z) and the normal speed
    # (moving with the two vertices) are linear in u, so m = μ − v_n = m0 + m1 u.
    v_a = jnp.sum(n * velocities, axis=-1)
    v_b = jnp.sum(n * jnp.roll(velocities, -1, axis=0), axis=-1)
    dv = (v_b - v_a) / edges.length
    m1 = jnp.sum(r_n * edges.tangent, axis=-1) - dv
    m0 = edges.d * jnp.sum(r_n * edges.normal, axis=-1) - v_a + edges.u_a * dv

    def flux(u, gauss_u):
        # E[(n·ẏ − v_n)⁺ | y] e^{−u²/2}: the density term's φ(m/s) e^{−u²/2} is one
        # exponential.
        return weighted_expected_positive_part(m0[:, None] + m1[:, None] * u,
                                               var_c[:, None], gauss_u, -0.5 * u * u)

    integral, int_flux = _edge_integrals(edges, hazard, flux)
    log_p = _log_prob(edges, integral, dtype)
    # f_y ds = e^{−d²/2} e^{−u²/2} / (2π det L) · (ℓ / ℓ_z) du, normalised by P(y ∈ F).
    log_scale = -0.5 * edges.d ** 2 - _LOG_2PI - white.log_det - log_p
    scale = jnp.exp(jnp.where(edges.far, 0.0, jnp.minimum(log_scale, _MAX_LOG_SCALE)))
    per_edge = int_flux * scale * ell / edges.length
    per_edge = jnp.where(ok & ~edges.far, per_edge, 0.0)
    return jnp.where(white.degenerate, 0.0, jnp.sum(per_edge))


def region_moments(A, C, cov):
    """`(S, R, V)`: `C Σ Cᵀ`, `C A Σ Cᵀ` (`Cov(ẏ, y)`), `C A Σ Aᵀ Cᵀ` for `C (2, q)`."""
    CA = C @ A
    S = C @ cov @ C.T
    R = CA @ cov @ C.T
    V = CA @ cov @ CA.T
    return 0.5 * (S + S.T), R, 0.5 * (V + V.T)


def hazard_at(hazard: RegionHazard, system, region, t, cov, side: str = "right"):
    """The hazard at `t` (0 where the region is off), given `Σ(t)`."""
    dtype = cov.dtype
    A = system.A(t)
    S, R, V = region_moments(A, system.C.astype(dtype), 0.5 * (cov + cov.T))
    vertices, velocities = region.vertices_at(t, side)
    h = region_hazard(hazard, vertices.astype(dtype), velocities.astype(dtype), S, R, V)
    return jnp.where(region.is_on(t, side), h, 0.0).astype(dtype)


def log_jump_factor(hazard: RegionHazard, region, t, S):
    """`log(P(y ∈ F⁻ ∩ F⁺) / P(y ∈ F⁻))` at a jump time `t` (switch-on: `log P(y ∈ F⁺)`), the
    fraction of the truncated-Gaussian survivors inside the new polygon too."""
    dtype = S.dtype
    left, _ = region.vertices_at(t, "left")
    right, _ = region.vertices_at(t, "right")
    left, right = left.astype(dtype), right.astype(dtype)
    both = intersect_polygons(left, right)
    log_right = log_prob_in_region(right, S, hazard)
    log_both = log_prob_in_region(both, S, hazard) - log_prob_in_region(left, S, hazard)
    on_left = region.is_on(t, "left")
    on_right = region.is_on(t, "right")
    return jnp.where(on_right, jnp.where(on_left, jnp.minimum(log_both, 0.0), log_right), 0.0)

