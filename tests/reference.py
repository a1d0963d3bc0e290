"""An independent, plain float64 reference of the paper's equations (numpy + scipy), written
separately from the library: Σ' = AΣ + ΣAᵀ + GGᵀ and P_a' = -C(t) P_a with Eq. (1)-(9)
transcribed term by term, solved with scipy's DOP853 at tight tolerances; and the helpers the
tests share to check against references (central differences, a program in a fresh
interpreter)."""

import numpy as np
from scipy.integrate import solve_ivp
from scipy.stats import norm


def N(x, a, A):  # Eq. (2)
    return np.exp(-((x - a) ** 2) / (2 * A)) / np.sqrt(2 * np.pi * A)


def E1(x, a, A):  # Eq. (3)
    if A <= 0:
        return float(x > a)
    return norm.cdf((x - a) / np.sqrt(A))


def E2(x, a, A):  # Eq. (4)
    return 1.0 - E1(x, a, A)


def hazard_paper(Sigma, A, C, dL, dU, dLdot, dUdot):
    """C = C1 + C2 + C3 + C4 of Eq. (1); walls may be ±inf."""
    Sy = C @ Sigma @ C  # Eq. (6)
    if Sy < 1e-200:
        return 0.0
    Srho = C @ Sigma @ A.T @ C
    Sydot = C @ A @ Sigma @ A.T @ C
    Sc = max(Sydot - Srho**2 / Sy, 0.0)  # Eq. (7)
    n = norm.cdf(dU / np.sqrt(Sy)) - norm.cdf(dL / np.sqrt(Sy))  # Eq. (5)
    total = 0.0
    if np.isfinite(dL):
        hL = dL * Srho / Sy  # Eq. (8)
        NL = N(dL, 0.0, Sy)
        NhL = N(hL, 0.0, Sc) if Sc > 0 else 0.0
        C1 = dLdot / n * NL * E2(hL, 0.0, Sc)
        C3 = 1 / n * NL * (Sc * NhL - hL * E2(hL, 0.0, Sc))
        total += C1 + C3
    if np.isfinite(dU):
        hU = dU * Srho / Sy  # Eq. (9)
        NU = N(dU, 0.0, Sy)
        NhU = N(hU, 0.0, Sc) if Sc > 0 else 0.0
        C2 = -dUdot / n * NU * E1(hU, 0.0, Sc)
        C4 = 1 / n * NU * (Sc * NhU + hU * E1(hU, 0.0, Sc))
        total += C2 + C4
    return total


def reference_p_hit(A_fn, G_fn, C, walls_fn, t0, t1, ts, cov0=None, t_on=None, rtol=1e-12,
                    atol=1e-15):
    """P_hit at `ts` by plain integration of [vec Σ, P_a] (no log space).

    `walls_fn(t) -> (dL, dU, dLdot, dUdot)` with removals already applied (±inf)."""
    q = len(C)
    cov0 = np.zeros((q, q)) if cov0 is None else np.asarray(cov0, float)
    t_on = t0 if t_on is None else t_on
    ts = np.asarray(ts, float)

    def cov_rhs(t, s):
        S = s.reshape(q, q)
        A, G = A_fn(t), G_fn(t)
        return (A @ S + S @ A.T + G @ G.T).ravel()

    # Phase 1: plant only, up to t_on.
    if t_on > t0:
        sol = solve_ivp(cov_rhs, (t0, t_on), cov0.ravel(), method="DOP853", rtol=rtol,
                        atol=atol)
        S_on = sol.y[:, -1].reshape(q, q)
    else:
        S_on = cov0
    Sy = C @ S_on @ C
    dL, dU, _, _ = walls_fn(t_on)
    if Sy > 0:
        n_on = norm.cdf(dU / np.sqrt(Sy)) - norm.cdf(dL / np.sqrt(Sy))
    else:
        n_on = float(dL < 0 < dU)

    def rhs(t, z):
        S = z[:-1].reshape(q, q)
        A = A_fn(t)
        dL, dU, vL, vU = walls_fn(t)
        haz = hazard_paper(S, A, C, dL, dU, vL, vU)
        return np.concatenate([cov_rhs(t, z[:-1]), [-haz * z[-1]]])

    out = np.zeros_like(ts)
    after = ts >= t_on
    if after.any():
        sol = solve_ivp(rhs, (t_on, ts[after][-1]), np.concatenate([S_on.ravel(), [n_on]]),
                        method="DOP853", rtol=rtol, atol=atol, t_eval=ts[after])
        out[after] = 1.0 - sol.y[-1]
    return out


def central_difference(f, x, h, entries=None):
    """`∂f/∂x_i ≈ (f(x + h_i e_i) - f(x - h_i e_i)) / (2 h_i)` for a scalar `f` of an array `x`,
    at each index `i` of `entries` (default: every entry of a 1-D `x`); `h` is one step or one
    per entry of `x`. `(len(entries),)` numpy array."""
    x = np.asarray(x, dtype=np.float64)
    steps = np.broadcast_to(np.asarray(h, dtype=np.float64), x.shape)
    out = []
    for i in range(x.shape[0]) if entries is None else entries:
        e = np.zeros_like(x)
        e[i] = steps[i]
        out.append((float(f(x + e)) - float(f(x - e))) / (2 * steps[i]))
    return np.asarray(out)


def path_central_differences(cost, control_points, speed, entries, h):
    """Central differences, step `h`, of a planar path's cost `cost(control_points, speed)` in
    the control-point coordinates `entries` (`(point, axis)` pairs) and in the speed `U`:
    `((len(entries),) numpy array, float)`. (`speed ± h` keeps the speed's type: a jitted
    `cost` is not traced again.)"""
    fd_points = central_difference(lambda cp: cost(cp, speed), control_points, h, entries)
    fd_speed = (float(cost(control_points, speed + h))
                - float(cost(control_points, speed - h))) / (2 * h)
    return fd_points, fd_speed


def json_from_python(program: str, env: dict, timeout: float) -> dict:
    """Run `program` (Python source) in a fresh interpreter with `env` added to this one's
    environment (settings read at import or backend start, e.g. `XLA_FLAGS`, `EQX_ON_ERROR`)
    and return the JSON object its last line of output prints."""
    import json
    import os
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", program], env=dict(os.environ, **env),
                         capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])
