"""The planning notebook's full-size "many candidates" scene: 400 random paths through a
channel with rocks and a ledge, 192 samples, scored by one batched call with 512 panels of 4
nodes. Round 1's batched engine deadlocked here (batched LAPACK calls in XLA's CPU pool);
`tests/test_stress.py` runs this script in subprocesses under a timeout. The walls are round
1's interpolated clearance walls (`walls="interpolated"`), the scene that deadlocked; the
exact walls with located jumps are tested in `tests/test_planar_jumps.py`.

Prints one line: `ok <candidates> <seconds> <min J> <max J>`."""

import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

import fxjax  # noqa: E402
from fxjax import planar  # noqa: E402


def main(num_candidates=400, num_samples=192, num_panels=512, seed=0):
    system = fxjax.examples.example1().system
    banks = [planar.Polyline([[-2.0, -2.0], [42.0, -2.0]]),
             planar.Polyline([[-2.0, 2.0], [42.0, 2.0]])]
    rocks = [planar.Disc([14.0, 0.75], 0.6), planar.Disc([27.0, -0.75], 0.6)]
    ledge = [planar.Polygon([[33.0, -2.0], [37.0, -2.0], [35.0, -1.3]])]
    obstacles = banks + rocks + ledge
    num_control = 8
    straight = jnp.stack([jnp.linspace(0.0, 40.0, num_control), jnp.zeros(num_control)], -1)
    offsets = 0.7 * jax.random.normal(jax.random.PRNGKey(seed), (num_candidates, num_control - 2))

    def path(offset):
        return planar.BSplinePath(straight.at[1:-1, 1].add(offset), 1.0)

    def corridor_fn(offset):
        return planar.corridor_from_path(path(offset), obstacles, num_samples=num_samples,
                                         walls="interpolated")

    clear = jax.vmap(lambda o: planar.path_is_clear(path(o), obstacles,
                                                     num_samples=num_samples))(offsets)
    offsets = offsets[jnp.asarray(clear)]
    durations = jax.vmap(lambda o: path(o).duration(num_samples))(offsets)
    T_max = float(jnp.max(durations))
    start = time.perf_counter()
    sol = fxjax.first_excursion_batch(system, corridor_fn, offsets, 0.0, T_max,
                                      ts=jnp.array([T_max]), num_panels=num_panels,
                                      nodes_per_panel=4, max_steps=int(1.5 * num_panels),
                                      throw=False)  # one fixed grid: what completes is tested
    J = fxjax.risk_cost(durations, sol.log_reliability[:, -1]).block_until_ready()
    print(f"ok {offsets.shape[0]} {time.perf_counter() - start:.2f} {float(J.min()):.4f} "
          f"{float(J.max()):.4f}", flush=True)


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:]))
