"""What the tests that run whole studies share: their small study files (3-4 cases of 1 s at
dt = 2 ms under scenario (b), the true mass sampled, no traces logged) and a plant of one's
own (`ActuatorLoss`); and a record of the programs compiled in a block."""

import contextlib
import logging
import re
from typing import ClassVar

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

import hosmjax as hj


def small_study(
    name: str,
    *,
    cases: int = 3,
    seed: int = 5,
    settle_time: float = 0.5,
    sinusoid: str = "switch_time = 0.3",
    noise: str | None = None,
    estimate_scale: float | None = None,
) -> str:
    """A study file: `sinusoid` holds the lines of its [disturbance.sinusoid] table, `noise`
    the grid of its noise levels (None: no [noise] table), `estimate_scale` the initial
    estimate errors' scale (None: the paper's)."""
    text = f"""
[study]
name = "{name}"
cases = {cases}
seed = {seed}
scenario = "b"
log_cases = 0

[simulation]
dt = 0.002
duration = 1.0

[metrics]
settle_time = {settle_time}

[plant]
m = {{dist = "normal", mean = 2.0, std = 0.1}}

[disturbance.sinusoid]
{sinusoid}
"""
    if noise is not None:
        text += f"\n[noise]\nstd = {{grid = {noise}}}\n"
    if estimate_scale is not None:
        text += f"\n[initial]\nestimate_scale = {estimate_scale}\n"
    return text


class ActuatorLoss(hj.AbstractPlant):
    """The paper's quadrotor whose torque inputs $u_2, u_3, u_4$ deliver only `efficiency`
    of what is commanded (a partial actuator loss): a plant of one's own, by composition."""

    inner: hj.Quadrotor
    efficiency: Float[Array, ""]

    state_names: ClassVar[tuple[str, ...]] = hj.Quadrotor.state_names

    def _delivered(self, u):
        e = self.efficiency
        return u * jnp.stack([jnp.ones_like(e), e, e, e])

    def vector_field(self, t, x, u, args):
        return self.inner.vector_field(t, x, self._delivered(u), args)

    def output(self, x):
        return self.inner.output(x)

    def failure(self, x) -> Int[Array, ""]:
        return self.inner.failure(x)

    def actuators(self, x, u):
        return self.inner.actuators(x, self._delivered(u))

    def tilt(self, x):
        return self.inner.tilt(x)

    def position_velocity(self, x):
        return self.inner.position_velocity(x)

    def default_state(self):
        return self.inner.default_state()


@contextlib.contextmanager
def compilations():
    """The names of the programs XLA compiles inside the block (`jax_log_compiles` logs every
    compilation, a load from the compilation cache included), in order."""
    names = []

    class Log(logging.Handler):
        def emit(self, record):
            m = re.search(r"Finished XLA compilation of jit\((\w+)\)", record.getMessage())
            if m:
                names.append(m.group(1))

    handler, logger = Log(), logging.getLogger("jax")
    logger.addHandler(handler)
    try:
        with jax.log_compiles(True):
            yield names
    finally:
        logger.removeHandler(handler)
