"""No compiled fxjax program calls LAPACK.

On XLA's CPU runtime a batched LAPACK custom call (vmapped, or inside a loop) fans its batch
out into the intra-op thread pool it runs on and waits; two running at once deadlock the pool
(round 1's full-size planar batch hung this way, see `docs/xla_cpu_lapack_deadlock.md`).
fxjax's small factorisations are matmul-only (`fxjax._linalg`). Each public entry point is
lowered here (lowering does not compile: cheap) and the custom calls of its program listed.
"""

import re

import jax
import jax.numpy as jnp
import pytest

import fxjax
from fxjax import planar

jax.config.update("jax_enable_x64", True)

EX1 = fxjax.examples.example1()
EX2 = fxjax.examples.example2()
TS = jnp.linspace(0.0, 10.0, 5)


def custom_calls(lowered) -> set[str]:
    text = lowered.as_text()
    return set(re.findall(r"custom_call @([\w.]+)", text)) | set(
        re.findall(r'custom_call_target="([^"]+)"', text))


def assert_no_lapack(lowered):
    calls = custom_calls(lowered)
    lapack = {c for c in calls if "lapack" in c.lower()}
    assert not lapack, f"LAPACK custom calls in a compiled fxjax program: {sorted(lapack)}"


def ex1_corridor(amp):
    return fxjax.Corridor(fxjax.SinusoidWall(-0.55, amp, 25.0),
                          fxjax.PiecewiseWall(jnp.array([6.0]), [0.6, 0.5]), t_on=1.0)


@pytest.mark.parametrize("method", fxjax.available_methods())
def test_joint_solve_and_its_gradient(method):
    def log_cost(amp, cov0):
        sol = fxjax.first_excursion(EX1.system, ex1_corridor(amp), 0.0, 10.0, ts=TS,
                                    cov0=cov0, method=method)
        return fxjax.risk_cost(sol, log=True)

    cov0 = 1e-4 * jnp.eye(4)
    assert_no_lapack(jax.jit(log_cost).lower(0.03, cov0))
    assert_no_lapack(jax.jit(jax.grad(log_cost)).lower(0.03, cov0))
    # A user's vmap over corridors batches every check and the solve.
    assert_no_lapack(jax.jit(jax.vmap(log_cost, in_axes=(0, None))).lower(
        jnp.array([0.01, 0.03]), cov0))


def test_time_varying_joint_solve_and_its_gradient():
    def log_cost(half_width):
        corridor = fxjax.Corridor(-half_width, half_width, t_off=80.0)
        return fxjax.risk_cost(fxjax.first_excursion(EX2.system, corridor, 0.0, 100.0,
                                                     ts=jnp.array([50.0, 100.0])), log=True)

    assert_no_lapack(jax.jit(jax.value_and_grad(log_cost)).lower(0.5))


@pytest.mark.parametrize("case", ["closed_form", "ode"])
def test_batched_solve_and_its_gradient(case):
    ex = EX1 if case == "closed_form" else EX2

    def total(amps):
        sol = fxjax.first_excursion_batch(
            ex.system, ex1_corridor, amps, 0.0, 10.0, ts=TS, covariance=case,
            num_panels=8, method="paper")
        return jnp.sum(sol.log_reliability)

    assert_no_lapack(jax.jit(jax.value_and_grad(total)).lower(jnp.array([0.01, 0.03])))


def test_monte_carlo_programs(monkeypatch):
    from fxjax import _montecarlo

    lowered = []
    for name in ("_prepare", "_run_chunk"):
        compiled = getattr(_montecarlo, name)

        def record(*args, __compiled=compiled, **kwargs):
            lowered.append(__compiled.lower(*args, **kwargs))
            return __compiled(*args, **kwargs)

        monkeypatch.setattr(_montecarlo, name, record)
    for ex in (EX1, EX2):
        fxjax.monte_carlo(ex.system, ex.corridor, 0.0, 4.0, ts=jnp.array([4.0]), num_paths=16,
                          key=jax.random.key(0), dt=0.5, cov0=1e-4 * jnp.eye(
                              ex.system.num_states))
    assert len(lowered) == 4
    for lo in lowered:
        assert_no_lapack(lo)


@pytest.mark.parametrize("engine", ["joint", "batch"])
def test_planar_cost_and_gradient(engine):
    obstacles = [planar.Polyline([[-2.0, -2.0], [22.0, -2.0]]),
                 planar.Polyline([[-2.0, 2.0], [22.0, 2.0]]), planar.Disc([10.0, 0.8], 0.5)]
    straight = jnp.stack([jnp.linspace(0.0, 20.0, 6), jnp.zeros(6)], -1)

    def cost(cp):
        return planar.path_risk_cost(planar.BSplinePath(cp, 1.0), obstacles, EX1.system,
                                     num_samples=32, engine=engine, num_panels=16)

    assert_no_lapack(jax.jit(jax.value_and_grad(cost)).lower(straight))


def test_spectral_moments_and_stationary_covariance():
    A, G, C = EX1.system.A.value, EX1.system.G.value, EX1.system.C
    A = A - 0.1 * jnp.eye(4)  # stable
    assert_no_lapack(jax.jit(jax.vmap(fxjax.spectral_moments, in_axes=(0, None, None))).lower(
        jnp.stack([A, 2 * A]), G, C))
    assert_no_lapack(jax.jit(jax.vmap(fxjax.stationary_covariance, in_axes=(0, None))).lower(
        jnp.stack([A, 2 * A]), G))


def test_the_check_itself_sees_lapack():
    # The detector finds the pattern that deadlocked round 1.
    lowered = jax.jit(jax.vmap(jax.scipy.linalg.expm)).lower(jnp.zeros((3, 8, 8)))
    assert any("lapack" in c for c in custom_calls(lowered))
