"""Where a clearance wall jumps: the times at which the first obstacle primitive a path's
normal ray meets changes, located with their gradients, and the extra panel ends beside a
disc tangency.

The switches are found at the path samples (the index of the first primitive hit changes
between samples `i` and `i + 1`) and located in that interval by bisection on the index, then
one Newton step on a continuous condition (the two distances equal, or the ray tangent to a
disc / through a segment's end) with the bisection point held fixed: the Newton step carries
the implicit-function-theorem gradient `dτ/dθ = -∂_θ g / ∂_t g` of the switch time `τ` with
respect to the control points and `U`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._path_geometry import PathGeometry
from ._rays import TANGENT_Q, Primitives

BISECTION_STEPS = 44  # interval / 2^44: below float64 resolution of t for any sane path

# Fixed panels meet the near-singular `sqrt(t - τ)` beside a disc tangency `τ` with a geometric
# ladder of extra panel ends (soft breaks: no jump there): the window edge, then
# `TANGENT_LAYERS` ends growing geometrically to `TANGENT_REACH` sample intervals from `τ`.
TANGENT_LAYERS = 4
TANGENT_REACH = 4.0


class _SampleSwitches(NamedTuple):
    """The switches of one side as the path samples see them (`sample_switches`)."""

    hits: jax.Array  # (N,) the first primitive hit at each sample ('none' = S + D)
    count: jax.Array  # switches found (may exceed `max_jumps`)
    interval: jax.Array  # (J,) the sample interval of each switch slot
    used: jax.Array  # (J,) slots holding a switch
    before: jax.Array  # (J,) the primitive hit before the switch
    after: jax.Array  # (J,) and after it
    kind: jax.Array  # (J,) 0 a crossing, 1 a primitive vanishes, 2 one appears
    tangent: jax.Array  # (J,) slots where a disc appears or vanishes


def sample_switches(geometry: PathGeometry, sign, max_jumps: int) -> _SampleSwitches:
    """The switches of one side at the path samples (the index of the first primitive hit
    changes between samples `i` and `i + 1`), classified from the rays at those two samples:
    the first `max_jumps` fill the slots; `count` and the disc tangencies decide whether the
    walls support the path (`walls_supported`). No gradient flows through these."""
    frozen = jax.lax.stop_gradient(geometry)
    knots = frozen.knots
    N = knots.shape[0]
    none = geometry.prims.size
    # Sample i lies in interval i (the last in the last): no search for it, O(N) not O(N²).
    intervals = jnp.minimum(jnp.arange(N), N - 2)
    strict = jax.vmap(lambda t, i: frozen.ray(t, sign, i)[0])(knots, intervals)
    hits = jax.vmap(_first_of, in_axes=(0, None))(strict, none)
    switch = hits[:-1] != hits[1:]
    count = jnp.sum(switch)
    (idx,) = jnp.nonzero(switch, size=max_jumps, fill_value=N - 2)
    used = jnp.arange(max_jumps) < count
    a = hits[idx]
    b = jnp.where(used, hits[idx + 1], hits[-1])
    # Classified at the samples on either side (the evaluations that found the switch: at a
    # bisection's bracket a ray tangent to a disc meets it or not by rounding, and a
    # vanishing disc could pass for a crossing).
    rows = jnp.arange(max_jumps)
    a_at_hi = jnp.isfinite(strict[idx + 1][rows, a])
    b_at_lo = jnp.isfinite(strict[idx][rows, b])
    crossing = a_at_hi & b_at_lo
    vanish = ~crossing & (a != none) & ~a_at_hi
    kind = jnp.where(crossing, 0, jnp.where(vanish, 1, 2))
    prim = jnp.where(kind == 1, a, b)
    num_segments = geometry.prims.starts.shape[0]
    tangent = used & (kind > 0) & (prim >= num_segments) & (prim < none)
    return _SampleSwitches(hits, count, idx, used, a, b, kind, tangent)


def _first_of(strict, none):
    # Ties: the first index; nothing hit: the last ('none'), not argmin's 0.
    return jnp.where(jnp.isfinite(jnp.min(strict)), jnp.argmin(strict), none)


def walls_supported(geometry: PathGeometry, max_jumps: int):
    """Whether exact walls with `max_jumps` slots per wall represent this path: no wall
    switches more than `max_jumps` times and the rays graze discs at most
    `tangent_slots(...)` times (both walls together). A boolean scalar, from the rays at the
    samples only (the same evaluations that `locate_switches` starts from)."""
    signs = jnp.array([-1.0, 1.0], geometry.knots.dtype)
    found = jax.vmap(lambda sign: sample_switches(geometry, sign, max_jumps))(signs)
    slots = tangent_slots(geometry.prims, max_jumps)
    return (jnp.max(found.count) <= max_jumps) & (jnp.sum(found.tangent) <= slots)


def locate_switches(geometry: PathGeometry, sign: float, max_jumps: int):
    """`(breaks (J,), pieces (J+1,), count, tau (J,), prim (J,), tangent (J,), kind (J,))`
    of one side: `count` switches at `breaks` (located at `tau`); `tangent` marks the slots
    where disc `prim` appears (`kind` 2) or vanishes (`kind` 1); `kind` 0 is a crossing."""
    found = sample_switches(geometry, sign, max_jumps)
    frozen = jax.lax.stop_gradient(geometry)
    knots = frozen.knots
    none = geometry.prims.size
    idx, used, a, b, kind = found.interval, found.used, found.before, found.after, found.kind

    def bisect(lo, hi, a, interval):
        # Inside sample interval `interval` throughout: no search for it in the loop.
        def body(_, bracket):
            lo, hi = bracket
            mid = 0.5 * (lo + hi)
            still = _first_of(frozen.ray(mid, sign, interval)[0], none) == a
            return jnp.where(still, mid, lo), jnp.where(still, hi, mid)
        return jax.lax.fori_loop(0, BISECTION_STEPS, body, (lo, hi))

    lo, hi = jax.vmap(bisect)(knots[idx], knots[idx + 1], a, idx)

    def refine(lo, hi, a, b, kind, interval):
        # One Newton step on the switch's condition g(t) = 0 from the (constant) bisection
        # point: exact gradient by the implicit function theorem.
        def g(geometry, t):
            _, exist, smooth = geometry.ray(t, sign, interval)
            diff = smooth[a] - smooth[b]
            diff = jnp.where(jnp.isfinite(diff), diff, 0.0)
            return jnp.where(kind == 0, diff, jnp.where(kind == 1, exist[a], exist[b]))

        t_star = 0.5 * (lo + hi)
        step, _ = implicit_newton_step(g, geometry, frozen, t_star)
        # The bracket is already at solver precision: keep the step inside it.
        width = hi - lo
        step = jnp.clip(step, -width, width)
        return t_star - step

    tau = jax.vmap(refine)(lo, hi, a, b, kind, idx)
    T = geometry.knots[-1]
    breaks = jnp.where(used, tau, T)
    pieces = jnp.concatenate([found.hits[:1], b])
    # Tangent ladders only where a disc appears or vanishes: the switches of that kind are
    # gathered into `tangent_slots(...)` slots (two per disc), so the unused ladders that
    # would otherwise become empty quadrature panels (five per switch slot) are not built.
    prim = jnp.where(kind == 1, a, b)
    return breaks, pieces, found.count, tau, prim, found.tangent, kind


def implicit_newton_step(g, geometry: PathGeometry | None, frozen: PathGeometry, t):
    """`(g(geometry, t) / ∂_t g, ∂_t g)` at a constant `t`: a Newton step for a root of
    `g(geometry, ·)` whose gradient is the implicit function theorem's, `-∂_θ g / ∂_t g`.
    The slope comes from the frozen geometry (`stop_gradient`), so only the value is
    differentiated: a first-order program, not the derivative of a `jvp`. At a root the
    two agree; elsewhere they differ by `g · ∂_θ(∂_t g) / (∂_t g)²`, which vanishes with `g`.
    `geometry=None`: a step on the frozen geometry alone (no gradient, one evaluation).
    A step is 0 where the slope is zero or anything is not finite."""
    t = jax.lax.stop_gradient(t)
    value, slope = jax.jvp(lambda s: g(frozen, s), (t,), (jnp.ones_like(t),))
    if geometry is not None:
        value = g(geometry, t)
    ok = jnp.isfinite(slope) & (jnp.abs(slope) > 0) & jnp.isfinite(value)
    return jnp.where(ok, value / jnp.where(ok, slope, 1.0), 0.0), slope


def tangent_slots(prims: Primitives, max_jumps: int) -> int:
    """Tangent-ladder slots of a path, both walls together (static): two per disc (passing
    a disc, a ray meets its edge where it appears and where it vanishes, on the side the
    disc is on), at most `max_jumps` per wall. Even: the ladders are shared out equally
    between the two walls' `soft_breaks` (panel ends; which wall holds one is immaterial)."""
    return min(2 * max_jumps, 2 * prims.centres.shape[0])


def tangent_ladder(geometry: PathGeometry, knots, sign, tau, prim, kind, used):
    """Soft breaks beside a switch at `tau` (`(1 + TANGENT_LAYERS,)`): where a disc `prim`
    appears (`kind == 2`, after `tau`) or vanishes (`kind == 1`, before), the window edge
    `q = TANGENT_Q` and a geometric ladder beyond it; all at `T` (harmless) otherwise.
    Only that disc's `q` is evaluated (`PathGeometry.disc_q`), not every primitive's ray."""
    prims = geometry.prims
    num_segments = prims.starts.shape[0]
    is_disc = used & (kind > 0) & (prim >= num_segments) & (prim < prims.size)
    side = jnp.where(kind == 1, -1.0, 1.0)
    T = knots[-1]
    disc = jnp.clip(prim - num_segments, 0, max(prims.centres.shape[0] - 1, 0))

    def q(g, t):
        return g.disc_q(t, sign, disc) - TANGENT_Q

    def newton(g: PathGeometry | None, t):
        step, slope = implicit_newton_step(q, g, frozen, t)
        return t - step, jnp.abs(slope)

    # At the tangency q(τ) = 0, so Newton's first step from τ is the linear guess
    # τ ± TANGENT_Q / |q'(τ)|, kept within one sample interval on the right side; one more
    # step on the frozen geometry, then one from that (constant) point whose gradient is the
    # implicit-function gradient of the edge (the quadrature's panel ends move with the path,
    # so its gradient is that of the computed value).
    frozen = jax.lax.stop_gradient(geometry)
    t_frozen = jax.lax.stop_gradient(tau)
    h = knots[1] - knots[0]
    _, slope = newton(None, t_frozen)
    guess = jnp.clip(TANGENT_Q / jnp.where(slope > 0, slope, 1.0), 0.0, h)
    edge, _ = newton(None, t_frozen + side * guess)
    edge, _ = newton(geometry, edge)
    width = jnp.clip(side * (edge - tau), 1e-3 * guess, h)
    width = jnp.where(is_disc & (width > 0), width, h)
    ratio = (TANGENT_REACH * h / width) ** (1.0 / TANGENT_LAYERS)
    ladder = tau + side * width * ratio ** jnp.arange(TANGENT_LAYERS + 1, dtype=tau.dtype)
    return jnp.where(is_disc, ladder, T)

