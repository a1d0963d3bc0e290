"""Bad input gets a clear error: at construction / trace time where values are concrete,
and from `eqx.error_if` inside jit where they are traced."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fxjax

EX1 = fxjax.examples.example1()
A1, G1, C1 = EX1.system.A.value, EX1.system.G.value, EX1.system.C
TS = jnp.linspace(0.0, 10.0, 3)


def solve(system=EX1.system, corridor=EX1.corridor, t0=0.0, t1=10.0, **kwargs):
    kwargs.setdefault("ts", TS)
    return fxjax.first_excursion(system, corridor, t0, t1, **kwargs)


@pytest.mark.parametrize(
    "A, G, C, match",
    [
        (jnp.zeros((3, 3)), G1, C1, r"A\(t\)` must have shape \(4, 4\)"),
        (A1, jnp.zeros((3, 2)), C1, r"G\(t\)` must have shape \(4, m\)"),
        (A1, G1, jnp.zeros((4, 4)), r"`C` must be a \(q,\) row"),
        (A1.at[0, 0].set(jnp.nan), G1, C1, "`A` contains NaN or inf"),
        (A1, G1.at[0, 0].set(jnp.inf), C1, "`G` contains NaN or inf"),
        (A1, G1.at[2, 0].set(0.1), C1, "C @ G = 0"),
    ],
)
def test_bad_plant_raises_at_construction(A, G, C, match):
    with pytest.raises(ValueError, match=match):
        fxjax.LinearSystem(A, G, C)


def test_time_varying_noise_on_output_is_caught_inside_the_solve():
    # C G(t) = 0 only for t < 5: the check samples G over the horizon.
    G = lambda t: G1.at[2, 0].set(jnp.where(t > 5.0, 0.1, 0.0))
    system = fxjax.LinearSystem(A1, G, C1)
    with pytest.raises(RuntimeError, match=r"C @ G\(t\) = 0"):
        solve(system)


def test_time_varying_nan_in_A_is_caught_inside_the_solve():
    system = fxjax.LinearSystem(lambda t: A1 * jnp.where(t > 7.0, jnp.nan, 1.0), G1, C1)
    with pytest.raises(RuntimeError, match=r"`A\(t\)` contains NaN or inf"):
        solve(system)


def test_bad_corridor_raises():
    with pytest.raises(ValueError, match="d_L < d_U"):
        fxjax.Corridor(0.5, 0.4)
    with pytest.raises(ValueError, match="d_L < d_U"):
        fxjax.Corridor(0.5, 0.5)
    with pytest.raises(ValueError, match="NaN"):
        fxjax.Corridor(jnp.nan, 0.5)
    with pytest.raises(ValueError, match="d_L < d_U"):
        fxjax.Corridor(-jnp.inf, -jnp.inf)
    with pytest.raises(ValueError, match="before `t_on`"):
        fxjax.Corridor(-1.0, 1.0, t_on=5.0, t_off=2.0)
    with pytest.raises(ValueError, match="must be finite"):
        fxjax.Corridor(-1.0, 1.0, t_on=jnp.inf)
    with pytest.raises(ValueError, match="scalar wall position"):
        fxjax.Corridor(jnp.zeros(3), 1.0)
    with pytest.raises(TypeError, match="callable"):
        fxjax.Corridor("wall", 1.0)
    with pytest.raises(ValueError, match="strictly increasing"):
        fxjax.InterpolatedWall([0.0, 2.0, 1.0], [0.1, 0.2, 0.3])


def test_crossing_time_varying_walls_are_caught_inside_the_solve():
    corridor = fxjax.Corridor(fxjax.SinusoidWall(0.0, 0.5, 20.0), 0.3)
    with pytest.raises(RuntimeError, match=r"d_L\(t\) < d_U\(t\)"):
        solve(corridor=corridor)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(t0=5.0, t1=5.0), "need t1 > t0"),
        (dict(t0=5.0, t1=1.0), "need t1 > t0"),
        (dict(ts=jnp.array([0.0, 20.0])), r"`ts` must lie in \[t0, t1\]"),
        (dict(ts=jnp.array([3.0, 1.0])), "non-decreasing"),
        (dict(ts=jnp.zeros((2, 2))), "1-D"),
        (dict(cov0=jnp.ones((3, 3))), r"`cov0` must have shape \(4, 4\)"),
        (dict(cov0=jnp.eye(4).at[0, 1].set(0.5)), "symmetric"),
        (dict(cov0=-jnp.eye(4)), "positive semi-definite"),
        (dict(cov0=jnp.eye(4) * jnp.nan), "NaN"),
        (dict(corridor=fxjax.Corridor(-1.0, 1.0, t_on=20.0)), r"`t_on` = 20.0 must lie in"),
    ],
)
def test_bad_solve_arguments_raise_value_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        solve(**kwargs)


def test_wrong_types_and_methods_raise():
    with pytest.raises(TypeError, match="fxjax.LinearSystem"):
        fxjax.first_excursion("plant", EX1.corridor, 0.0, 1.0, ts=[1.0])
    with pytest.raises(TypeError, match="fxjax.Corridor"):
        fxjax.first_excursion(EX1.system, (-1.0, 1.0), 0.0, 1.0, ts=[1.0])
    with pytest.raises(ValueError, match="unknown method 'bogus'"):
        solve(method="bogus")
    with pytest.raises(TypeError, match="`ts`"):
        fxjax.first_excursion(EX1.system, EX1.corridor, 0.0, 1.0, ts=None)


def test_traced_bad_values_are_caught_inside_jit():
    @jax.jit
    def f(t1, cov0):
        return solve(t1=t1, ts=jnp.array([1.0]), cov0=cov0).p_hit

    with pytest.raises(RuntimeError, match="need t1 > t0"):
        f(-1.0, jnp.zeros((4, 4)))
    with pytest.raises(RuntimeError, match="positive semi-definite"):
        f(10.0, -jnp.eye(4))
    assert np.isfinite(float(f(10.0, jnp.zeros((4, 4)))[0]))


def test_wall_returning_a_vector_names_the_wall():
    with pytest.raises(ValueError, match=r"the upper wall must return a scalar .* shape \(3,\)"):
        fxjax.Corridor(-1.0, lambda t: jnp.ones(3) * t)


@pytest.mark.parametrize("kwargs, match", [
    (dict(T=0.0, log_reliability=-0.1), "`T` must be positive"),
    (dict(T=-1.0, p_hit=0.1), "`T` must be positive"),
    (dict(T=1.0, p_hit=1.5), r"`p_hit` must lie in \[0, 1\]"),
    (dict(T=1.0, p_hit=-0.1), r"`p_hit` must lie in \[0, 1\]"),
    (dict(T=1.0, log_reliability=0.2), "log P_a must be <= 0"),
])
def test_risk_cost_rejects_impossible_inputs(kwargs, match):
    T = kwargs.pop("T")
    with pytest.raises(ValueError, match=match):
        fxjax.risk_cost(T, **kwargs)
    # The same check, traced.
    name, value = next(iter(kwargs.items()))
    f = jax.jit(lambda T, v: fxjax.risk_cost(T, **{name: v}))
    with pytest.raises(RuntimeError, match=match):
        f(T, value).block_until_ready()


def test_piecewise_wall_needs_one_more_piece_than_breaks():
    with pytest.raises(ValueError, match="needs 3 pieces, got 2"):
        fxjax.PiecewiseWall([1.0, 2.0], [0.5, 0.4])
    with pytest.raises(ValueError, match="strictly increasing"):
        fxjax.PiecewiseWall([2.0, 1.0], [0.5, 0.4, 0.3])


def test_option_helpers_name_the_option_and_what_to_pass():
    # One helper per kind of option, used by every engine: the message names the option and
    # lists the choices or the bound.
    from fxjax._validation import check_choice, check_int, check_key

    assert check_choice("crossing", "grid", ("hermite", "grid")) == "grid"
    with pytest.raises(ValueError, match=r"`crossing` must be one of 'hermite', 'grid'; got 'x'"):
        check_choice("crossing", "x", ("hermite", "grid"))
    with pytest.raises(ValueError, match="`engine` must be one of"):
        check_choice("engine", None, ("auto", "joint"))
    assert check_int("num_paths", np.int64(3)) == 3
    assert check_int("num_trajectories", 0, minimum=0) == 0
    with pytest.raises(ValueError, match="`num_paths` must be at least 1, got 0"):
        check_int("num_paths", 0)
    for bad in (True, 2.0, "2"):
        with pytest.raises(TypeError, match="`chunk_size` must be an int"):
            check_int("chunk_size", bad)
    key = jax.random.key(0)
    assert check_key(key) is key
    assert check_key(jax.random.PRNGKey(0)).shape == (2,)
    with pytest.raises(ValueError, match="single PRNG key"):
        check_key(jax.random.split(key, 2))
    with pytest.raises(TypeError, match=r"jax\.random\.key\(0\)"):
        check_key(0)


def _has_host_callback(fn, *args) -> bool:
    """Whether the program of `fn(*args)` calls back to Python (`eqx.error_if` does), which
    JAX's persistent compilation cache refuses to store."""
    return "callback" in str(jax.make_jaxpr(fn)(*args))


@pytest.mark.parametrize("engine", ["quadrature", "batch"])
def test_throw_false_reports_failed_traced_checks_in_result_without_callbacks(engine):
    """`throw=False`: a failed value check of traced inputs is `RESULTS.invalid_input`, and
    the compiled program has no host callback (so the persistent cache can keep it)."""
    def solve_with(shift, throw):
        if engine == "batch":
            return fxjax.first_excursion_batch(
                EX1.system, lambda p: fxjax.Corridor(-0.5 + p[0], 0.6), shift[None, None],
                0.0, 10.0, ts=TS, throw=throw)
        return fxjax.first_excursion(EX1.system, fxjax.Corridor(-0.5 + shift, 0.6), 0.0,
                                     10.0, ts=TS, throw=throw)

    f = jax.jit(lambda shift: solve_with(shift, False))
    assert not _has_host_callback(lambda s: solve_with(s, False).p_hit, 0.0)
    assert _has_host_callback(lambda s: solve_with(s, True).p_hit, 0.0)
    assert bool(jnp.all(f(0.0).result == fxjax.RESULTS.successful))
    assert bool(jnp.all(f(1.5).result == fxjax.RESULTS.invalid_input))  # d_L >= d_U
    with pytest.raises(RuntimeError, match="d_L"):
        jax.jit(lambda shift: solve_with(shift, True).p_hit)(1.5)
