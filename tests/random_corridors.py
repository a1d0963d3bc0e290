"""Random first-excursion problems drawn the way users' problems come, for the property tests
of the quadrature engine's error control (`tests/test_quadrature_error.py`) and its benchmark
(`benchmarks/quadrature_accuracy.py`).

Plants: a 2-state oscillator with natural frequency `ω ∈ [0.3, 3]` and damping
`ζ ∈ [0.05, 0.8]` (unit stationary standard deviation), or Example 1's 4-state plant. Walls:
sinusoids at 2-4 stationary standard deviations, amplitude up to 30 % of the level, periods
log-uniform from a tenth of the plant's natural period to 60 s. Horizons: log-uniform from 5
to 10⁴ natural periods, capped at 300 periods of the fastest wall (the tight reference's
cost). With chances: a one-sided corridor, a switch-on `t_on`, a `PiecewiseWall` jump of the
upper wall, a given `cov0`.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import scipy.linalg

import fxjax

EX1 = fxjax.examples.example1()


@dataclasses.dataclass
class Case:
    system: fxjax.LinearSystem
    params: np.ndarray  # (2, 4): per wall (level, amplitude, period, phase), lower then upper
    t1: float
    t_on: float
    jump: tuple[float, float] | None  # (time, new upper level) or None
    one_sided: bool
    cov0: np.ndarray | None
    description: str

    @property
    def ts(self):
        return jnp.linspace(0.0, self.t1, 9)

    def corridor_fn(self):
        return corridor_fn(self.one_sided, self.jump is not None)

    def packed(self):
        """The corridor's parameters as one array (for `corridor_fn`)."""
        jump = self.jump if self.jump is not None else (0.0, 0.0)
        return jnp.asarray(np.concatenate([self.params.reshape(-1), [self.t_on, *jump]]))

    def corridor(self):
        return self.corridor_fn()(self.packed())


def _sinusoid(row, sign):
    level, amplitude, period, phase = row[0], row[1], row[2], row[3]
    return fxjax.SinusoidWall(sign * level, amplitude, period, phase)


@dataclasses.dataclass(frozen=True)
class _CorridorFn:
    one_sided: bool
    with_jump: bool

    def __call__(self, p):
        rows = p[:8].reshape(2, 4)
        lower = -jnp.inf if self.one_sided else _sinusoid(rows[0], -1.0)
        upper = _sinusoid(rows[1], 1.0)
        if self.with_jump:
            after = fxjax.SinusoidWall(p[10], rows[1, 1], rows[1, 2], rows[1, 3])
            upper = fxjax.PiecewiseWall(p[9:10], [upper, after])
        return fxjax.Corridor(lower, upper, t_on=p[8])


def corridor_fn(one_sided: bool, with_jump: bool):
    """`p -> Corridor` for one of the four layouts (shared, so compiled programs are too)."""
    return _CorridorFn(one_sided, with_jump)


def oscillator(omega, zeta, dtype=np.float64):
    """`ÿ + 2ζω ẏ + ω² y = g w`, state `(y, ẏ)`, `g` for unit stationary variance."""
    g = np.sqrt(4 * zeta * omega**3)
    A = np.array([[0.0, 1.0], [-omega**2, -2 * zeta * omega]], dtype)
    G = np.array([[0.0], [g]], dtype)
    return fxjax.LinearSystem(A, G, np.array([1.0, 0.0], dtype))


def stationary(system):
    A, G = np.asarray(system.A(0.0)), np.asarray(system.G(0.0))
    return scipy.linalg.solve_continuous_lyapunov(A, -G @ G.T)


def draw(rng: np.random.Generator) -> Case:
    if rng.uniform() < 0.25:
        system = EX1.system
        omega = float(np.max(np.abs(np.linalg.eigvals(np.asarray(system.A(0.0))))))
        name = "example-1 plant"
    else:
        omega, zeta = rng.uniform(0.3, 3.0), rng.uniform(0.05, 0.8)
        system = oscillator(omega, zeta)
        name = f"oscillator ω={omega:.2f} ζ={zeta:.2f}"
    sigma_stat = np.sqrt(float(np.asarray(system.C) @ stationary(system) @ np.asarray(system.C)))
    natural = 2 * np.pi / omega
    params = np.zeros((2, 4))
    for i in range(2):
        level = rng.uniform(2.0, 4.0) * sigma_stat
        period = np.exp(rng.uniform(np.log(0.1 * natural), np.log(60.0)))
        params[i] = (level, rng.uniform(0.0, 0.3) * level, period, rng.uniform(0, 2 * np.pi))
    t1 = natural * np.exp(rng.uniform(np.log(5.0), np.log(1e4)))
    t1 = float(min(t1, 300.0 * params[:, 2].min()))
    one_sided = rng.uniform() < 0.25
    t_on = float(rng.uniform(0.0, 0.5 * t1)) if rng.uniform() < 0.25 else 0.0
    jump = None
    if rng.uniform() < 0.25:
        jump = (float(rng.uniform(t_on, t1)), float(params[1, 0] * rng.uniform(0.8, 1.2)))
    cov0 = stationary(system) * rng.uniform(0.2, 1.0) if rng.uniform() < 0.3 else None
    desc = (f"{name}, T={t1:.4g}, periods {params[0, 2]:.3g}/{params[1, 2]:.3g} s"
            f"{', one-sided' if one_sided else ''}{f', t_on={t_on:.3g}' if t_on else ''}"
            f"{', jump' if jump else ''}{', cov0' if cov0 is not None else ''}")
    return Case(system, params, t1, t_on, jump, one_sided, cov0, desc)


def reference(case: Case, corridor=None):
    """A tight joint solve: Dopri8 at rtol 1e-11, atol 1e-14."""
    corridor = case.corridor() if corridor is None else corridor
    return fxjax.first_excursion(case.system, corridor, 0.0, case.t1, ts=case.ts,
                                 cov0=case.cov0, engine="joint", rtol=1e-11, atol=1e-14,
                                 max_steps=1_000_000).p_hit


def tolerance(p_ref):
    """What the default must meet: `max(1e-6, 1e-5 P)`."""
    return np.maximum(1e-6, 1e-5 * np.asarray(p_ref))
