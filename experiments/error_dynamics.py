"""True-state loop against the linear error dynamics e'''' + l3 e''' + ... + l0 e = 0.

For dt in 1e-2, 1e-3, 1e-4 the sampled-data loop (zero-order hold) is compared with an
adaptive diffrax (Dopri8, rtol 1e-12) solution of the linear error ODE from the same
initial error derivatives; prints the maximum deviation over 3 s and its order in dt.

    .venv/bin/python experiments/error_dynamics.py
"""

from __future__ import annotations

import argparse
import json

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

import hosmjax as hj

jax.config.update("jax_enable_x64", True)  # hosmjax computes in float64


def linear_error_solution(loop, x0, ts):
    lie = hj.quadrotor_lie_derivatives(x0, loop.nominal)
    yd = loop.reference.derivatives(jnp.zeros(()), 4)
    e0 = lie.along_f[:4].T - yd[:4].T
    lp, ly = loop.controller.gains.position, loop.controller.gains.yaw

    def field(t, y, args):
        pos, yaw = y
        return (
            jnp.concatenate([pos[:, 1:], -(pos @ lp)[:, None]], axis=1),
            jnp.stack([yaw[1], -(yaw @ ly)]),
        )

    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field), diffrax.Dopri8(), t0=0.0, t1=float(ts[-1]), dt0=1e-3,
        y0=(e0[:3], e0[3, :2]), saveat=diffrax.SaveAt(ts=jnp.asarray(ts)),
        stepsize_controller=diffrax.PIDController(rtol=1e-12, atol=1e-14), max_steps=100_000,
    )  # fmt: skip
    pos, yaw = sol.ys
    return jnp.concatenate([pos[:, :, 0], yaw[:, :1]], axis=1)


def deviation(dt, duration=3.0):
    loop = hj.paper_loop(derivative_source="true", inner_state="true",
                         compensate_disturbance=False)  # fmt: skip
    case = hj.paper_case("a")
    cfg = hj.SimulationConfig(dt=dt, duration=duration, log_every=int(round(0.01 / dt)))
    tr = hj.simulate_batch(loop, hj.stack_cases([case]), cfg).trajectory
    e_sim = np.asarray(tr.tracking_error[0])
    e_lin = np.asarray(linear_error_solution(loop, case.x0, tr.t[0]))
    return float(np.max(np.abs(e_sim - e_lin))), float(np.max(np.abs(e_lin)))


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--dts", type=float, nargs="+", default=[1e-2, 1e-3, 1e-4])
    a = p.parse_args(argv)
    rows = []
    for dt in a.dts:
        dev, scale = deviation(dt)
        rows.append(dict(dt=dt, max_deviation=dev, max_error=scale))
        print(f"dt={dt:g}: max |e_sim - e_linear| = {dev:.3e} (max |e| = {scale:.3f})", flush=True)
    for r0, r1 in zip(rows, rows[1:], strict=False):
        order = np.log(r0["max_deviation"] / r1["max_deviation"]) / np.log(r0["dt"] / r1["dt"])
        print(f"order between dt={r0['dt']:g} and {r1['dt']:g}: {order:.3f}")
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
