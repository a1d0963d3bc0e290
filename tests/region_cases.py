"""The region cases checked against Monte Carlo (`tests/test_region.py` at small sizes,
`benchmarks/region.py` at >= 1e5 paths): a two-channel output of a 4-state plant (two
lightly damped oscillators, optionally coupled and mixed) inside a convex polygon.

- `rotated_rectangle`: correlated channels (mixed outputs and a coupling) in a rectangle
  rotated by 30 degrees;
- `narrowing_hexagon`: a hexagon that shrinks and drifts;
- `switch_on_and_jump`: a rectangle that switches on at t = 2 and narrows at t = 6
  (`PiecewiseRegion`);
- `square_two_equal_channels`: two independent channels of equal statistics in a square,
  where the worst single channel (a 1-D corridor) misses about half of the excursions.

Each case is a dict with `system`, `region`, `t1`, `ts`, `cov0` and `one_d`: the scalar
systems and corridors of the 1-D approximation (each channel against the polygon's extent
in that channel, for the cases where the polygon is an axis-aligned rectangle).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import fxjax


def oscillator(omega, zeta, g):
    return (np.array([[0.0, 1.0], [-omega**2, -2 * zeta * omega]]), np.array([[0.0], [g]]))


def plant(omegas=(1.0, 1.7), zetas=(0.3, 0.4), gains=(0.6, 0.9), coupling=0.0, mix=0.0):
    """Two oscillators (`x = (y₁, ẏ₁, y₂, ẏ₂)`), the second driven by the first's position
    (`coupling`), observed as `y = (y₁ + mix·y₂, y₂ − mix·y₁)`."""
    (A1, G1), (A2, G2) = (oscillator(w, z, g) for w, z, g in zip(omegas, zetas, gains))
    A = np.block([[A1, np.zeros((2, 2))], [np.zeros((2, 2)), A2]])
    A[3, 0] = coupling
    G = np.block([[G1, np.zeros((2, 1))], [np.zeros((2, 1)), G2]])
    C = np.array([[1.0, 0.0, mix, 0.0], [-mix, 0.0, 1.0, 0.0]])
    return fxjax.LinearSystem(A, G, C)


def rectangle(lo1, hi1, lo2, hi2):
    return np.array([[lo1, lo2], [hi1, lo2], [hi1, hi2], [lo1, hi2]])


def rotate(vertices, angle):
    c, s = np.cos(angle), np.sin(angle)
    return vertices @ np.array([[c, s], [-s, c]])


class NarrowingHexagon(eqx.Module):
    """`(1 − rate·t)(a cos θ, b sin θ) + (drift·t, 0)`, θ = 0, 60, ..., 300 degrees."""

    a: jax.Array
    b: jax.Array
    rate: jax.Array
    drift: jax.Array

    def __call__(self, t):
        theta = jnp.linspace(0, 2 * jnp.pi, 7)[:-1]
        shrink = 1.0 - self.rate * t
        return jnp.stack([self.a * shrink * jnp.cos(theta) + self.drift * t,
                          self.b * shrink * jnp.sin(theta)], -1)


T1 = 12.0


def _ts(t1=T1):
    return np.linspace(0.0, t1, 7)


def rotated_rectangle():
    return dict(system=plant(coupling=0.5, mix=0.4),
                region=fxjax.ConvexPolygon(rotate(rectangle(-1.3, 1.5, -1.0, 0.9),
                                                  np.pi / 6)),
                t1=T1, ts=_ts(), cov0=None, one_d=None)


def narrowing_hexagon():
    region = fxjax.ConvexPolygon(NarrowingHexagon(*map(jnp.asarray, (2.2, 1.7, 0.03, 0.04))))
    return dict(system=plant(coupling=0.5), region=region, t1=T1, ts=_ts(), cov0=None,
                one_d=None)


def switch_on_and_jump():
    before = rectangle(-1.6, 1.6, -1.4, 1.4)
    after = rectangle(-1.1, 1.3, -1.2, 1.0)
    region = fxjax.PiecewiseRegion(6.0, [before, after], t_on=2.0)
    return dict(system=plant(), region=region, t1=T1, ts=_ts(), cov0=0.02 * np.eye(4),
                one_d=None)


def square_two_equal_channels():
    system = plant(omegas=(1.0, 1.0), zetas=(0.3, 0.3), gains=(0.6, 0.6))
    half = 1.3
    A1, G1 = oscillator(1.0, 0.3, 0.6)
    channel = fxjax.LinearSystem(A1, G1, np.array([1.0, 0.0]))
    return dict(system=system, region=fxjax.ConvexPolygon(rectangle(-half, half, -half, half)),
                t1=T1, ts=_ts(), cov0=None,
                one_d=[(channel, fxjax.Corridor(-half, half))] * 2)


CASES = {"rotated_rectangle": rotated_rectangle, "narrowing_hexagon": narrowing_hexagon,
         "switch_on_and_jump": switch_on_and_jump,
         "square_two_equal_channels": square_two_equal_channels}
