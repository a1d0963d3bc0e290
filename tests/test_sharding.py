"""The candidate batch of `first_excursion_batch` sharded over 4 (virtual CPU) devices gives
the same numbers as one device (to rounding). Runs in a subprocess, because the device count
is fixed when JAX starts."""

import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent("""
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    import fxjax

    assert jax.device_count() == 4, jax.devices()
    ex = fxjax.examples.example1()

    def corridor(p):
        return fxjax.Corridor(fxjax.SinusoidWall(-0.55, p[0], 25.0),
                              fxjax.SinusoidWall(0.60, p[1], 40.0), t_on=p[2])

    # 7 candidates (not a multiple of 4: padded), per-candidate switch-on times.
    params = jnp.stack([jnp.linspace(0.0, 0.08, 7), jnp.linspace(-0.05, 0.05, 7),
                        jnp.linspace(0.0, 12.0, 7)], -1)
    kw = dict(ts=ex.ts(11), num_panels=8)
    sharded = fxjax.first_excursion_batch(ex.system, corridor, params, 0.0, 40.0, **kw)
    single = fxjax.first_excursion_batch(ex.system, corridor, params, 0.0, 40.0,
                                         devices=jax.devices()[:1], **kw)
    # Each candidate is computed by the same operations on every layout; XLA may vectorise a
    # reduction differently for a different per-device batch, so allow a few ulp (measured:
    # at most 1 ulp, 2e-16 relative).
    np.testing.assert_allclose(np.asarray(sharded.log_reliability),
                               np.asarray(single.log_reliability), rtol=1e-15, atol=1e-300)
    print("OK", float(sharded.p_hit[3, -1]))
""")


@pytest.mark.timeout(360)  # the subprocess's own timeout (300 s) fires first
def test_sharded_batch_equals_single_device():
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                        " --xla_force_host_platform_device_count=4").strip()
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "OK" in out.stdout
