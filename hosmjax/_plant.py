r"""The plant: an abstract interface and the paper's quadrotor (`docs/model.md`, "Plants").

A plant is a small `eqx.Module` holding its true parameters; the loop asks it for

- its dynamics in the package's one signature, `vector_field(t, x, u, args)`, with the
  disturbance and the held wind in `args` (a `PlantArgs`), so that `jax.jacfwd`, `jax.jvp`
  and diffrax take it as it is;
- its measured outputs $y = h(x)$;
- its own failure checks (`failure`: a non-finite state, a state beyond its envelope), as
  status codes, so that a failing case of a `vmap`-ed batch is frozen and flagged;
- what the loop logs and its metrics read: the applied controls and actuator forces, the
  attitude excursion, the true position and velocity.

The loop's controllers and observers are written for the outputs $(x_0, y_0, z_0, \psi)$
with vector relative degree $(4, 4, 4, 2)$ (`docs/model.md`, "Dynamics"): a plant of one's
own keeps those outputs and may change its state, dynamics, actuators and envelope (rotor
dynamics, another aerodynamic model, actuator limits).
"""

from __future__ import annotations

import abc
import math
from typing import ClassVar, final

import diffrax
import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from ._disturbances import AbstractDisturbance
from ._lie import flow_derivatives
from ._model import (
    INPUT_NAMES,
    OUTPUT_NAMES,
    STATE_NAMES,
    QuadrotorParams,
    _quadrotor_rhs_parts,
    hover_state,
    quadrotor_rhs,
    rotor_forces,
)
from ._status import Status
from ._validation import check_range


class PlantArgs(eqx.Module):
    """The `args` of a plant's vector field: the disturbance and the wind held over the
    control period (the Dryden gust velocity, zero without turbulence)."""

    disturbance: AbstractDisturbance
    wind: Float[Array, "3"]


class AbstractPlant(eqx.Module):
    r"""A plant of the closed loop (abstract; concrete plants are final).

    **Abstract methods**

    - `vector_field(t, x, u, args)`: $x' = F(t, x, u)$ with the disturbance of `args`
      (`PlantArgs`).
    - `output(x)`: the measured outputs $h(x)$, $(x_0, y_0, z_0, \psi)$.
    - `failure(x)`: `Status.OK`, or the code of a failed state (`Status.NAN` for a
      non-finite one, `Status.TILT_LIMIT` for one beyond the envelope), as an int32 scalar.
    - `actuators(x, u)`: the applied controls and the actuator forces, `(controls, forces)`
      (the chattering metrics read the forces).
    - `tilt(x)`: the attitude excursion [rad] (the peak-tilt metric).
    - `position_velocity(x)`: the true position and velocity, shape (3, 2) (the estimation
      error of the observers' first two rows).
    - `default_state()`: the state a case starts from when it names none.

    **Solver form.** `solver_term()`, `to_solver_state(x)` and `from_solver_state(s)` give
    the diffrax term and the pytree in which the plant's solver steps the state (default: the
    state array and `vector_field` itself, with `args = (u, PlantArgs)`); a plant may step in
    a faster form, as `Quadrotor` does.

    `output_derivatives` (concrete) gives $y^{(k)}$ of the disturbed plant at a held input by
    nested `jax.jvp` of `vector_field` and `output`.
    """

    state_names: ClassVar[tuple[str, ...]]
    output_names: ClassVar[tuple[str, ...]] = OUTPUT_NAMES

    @abc.abstractmethod
    def vector_field(
        self, t: Float[Array, ""], x: Float[Array, " n"], u: Float[Array, " m"], args: PlantArgs
    ) -> Float[Array, " n"]:
        """The plant's dynamics $x' = F(t, x, u)$."""

    @abc.abstractmethod
    def output(self, x: Float[Array, " n"]) -> Float[Array, "4"]:
        """The measured outputs $h(x)$."""

    @abc.abstractmethod
    def failure(self, x: Float[Array, " n"]) -> Int[Array, ""]:
        """`Status.OK` or the status code of a failed state."""

    @abc.abstractmethod
    def actuators(
        self, x: Float[Array, " n"], u: Float[Array, " m"]
    ) -> tuple[Float[Array, " c"], Float[Array, " a"]]:
        """The applied controls and the actuator forces at state `x` and input `u`."""

    @abc.abstractmethod
    def tilt(self, x: Float[Array, " n"]) -> Float[Array, ""]:
        """The attitude excursion [rad]."""

    @abc.abstractmethod
    def position_velocity(self, x: Float[Array, " n"]) -> Float[Array, "3 2"]:
        """The true position (column 0) and velocity (column 1)."""

    @abc.abstractmethod
    def default_state(self) -> Float[Array, " n"]:
        """The state a case starts from when it names none."""

    def solver_term(self) -> diffrax.AbstractTerm:
        """The diffrax term of the plant's solver, called with `args = (u, PlantArgs)`."""
        return diffrax.ODETerm(lambda t, x, a: self.vector_field(t, x, a[0], a[1]))

    def to_solver_state(self, x: Float[Array, " n"]):
        """The state in the form `solver_term` steps."""
        return x

    def from_solver_state(self, s) -> Float[Array, " n"]:
        """The state array back from the solver's form."""
        return s

    def output_derivatives(
        self,
        t: Float[Array, ""],
        x: Float[Array, " n"],
        u: Float[Array, " m"],
        args: PlantArgs,
        order: int = 4,
    ) -> Float[Array, "order+1 4"]:
        r"""$y^{(k)}(t)$, $k = 0..$`order`, of the disturbed plant at the held input `u`, by
        nested `jax.jvp` along the time-augmented field $(1, F(t, x, u))$ (`docs/model.md`,
        "Ground truth")."""

        def field(tx):
            return jnp.concatenate(
                [jnp.ones(1, tx.dtype), self.vector_field(tx[0], tx[1:], u, args)]
            )

        tx = jnp.concatenate([jnp.atleast_1d(t), x])
        return flow_derivatives(field, lambda tx_: self.output(tx_[1:]), tx, order)


@final
class Quadrotor(AbstractPlant):
    r"""The paper's quadrotor, equations (1)-(7) (`docs/model.md`, "Dynamics"): the 14-state
    extended model `quadrotor_rhs` with the disturbance $A(t, x, w)$ of `args`.

    **Fields**

    - `params`: its true parameters (`QuadrotorParams`).
    - `tilt_limit` [rad] in $(0, \pi/2]$: roll or pitch beyond it fails the case (default
      1.4; the Euler-angle model is singular at $\pi/2$).

    The solver steps the state as a tuple of 14 scalars (`solver_term`): under `vmap` every
    component is then a contiguous array over the cases. With the state as one (14,) array,
    each stage's derivative is a concatenation, which XLA's fused loops evaluate element by
    element (the case axis strided, the shared sines recomputed per component). The values
    are those of the array form up to rounding.
    """

    params: QuadrotorParams = eqx.field(default_factory=QuadrotorParams)
    tilt_limit: Float[Array, "*batch"] = eqx.field(default=1.4, converter=jnp.asarray)

    state_names: ClassVar[tuple[str, ...]] = STATE_NAMES
    input_names: ClassVar[tuple[str, ...]] = INPUT_NAMES

    def __check_init__(self):
        check_range(
            "Quadrotor.tilt_limit", self.tilt_limit, low=0.0, high=math.pi / 2,
            high_inclusive=True,
        )  # fmt: skip

    def vector_field(
        self, t: Float[Array, ""], x: Float[Array, "14"], u: Float[Array, "4"], args: PlantArgs
    ) -> Float[Array, "14"]:
        A = args.disturbance(t, x, args.wind)
        return quadrotor_rhs(x, u, A, self.params)

    def output(self, x: Float[Array, "14"]) -> Float[Array, "4"]:
        return x[0:4]

    def failure(self, x: Float[Array, "14"]) -> Int[Array, ""]:
        finite = jnp.all(jnp.isfinite(x))
        return jnp.select(
            [~finite, self.tilt(x) > self.tilt_limit],
            [Status.NAN, Status.TILT_LIMIT],
            Status.OK,
        ).astype(jnp.int32)

    def actuators(
        self, x: Float[Array, "14"], u: Float[Array, "4"]
    ) -> tuple[Float[Array, "4"], Float[Array, "4"]]:
        """The applied controls $(u_1 = \\zeta, u_2, u_3, u_4)$ and the rotor forces they
        need (`rotor_forces`)."""
        controls = jnp.concatenate([x[12:13], u[1:]])
        return controls, rotor_forces(controls, self.params)

    def tilt(self, x: Float[Array, "14"]) -> Float[Array, ""]:
        r"""$\max(|\theta|, |\phi|)$."""
        return jnp.maximum(jnp.abs(x[4]), jnp.abs(x[5]))

    def position_velocity(self, x: Float[Array, "14"]) -> Float[Array, "3 2"]:
        return jnp.stack([x[0:3], x[6:9]], axis=1)

    def default_state(self) -> Float[Array, "14"]:
        """At rest in hover at the origin (`hover_state`)."""
        return hover_state(self.params)

    def hover(
        self, position: ArrayLike = (0.0, 0.0, 0.0), psi: ArrayLike = 0.0
    ) -> Float[Array, "14"]:
        """At rest in hover at `position` with yaw `psi` (`hover_state`)."""
        return hover_state(self.params, position=position, psi=psi)

    def solver_term(self):
        return diffrax.ODETerm(self._tuple_vector_field)

    def _tuple_vector_field(self, t, xs, args):
        """`vector_field` on the state as a tuple of 14 scalars."""
        u, plant_args = args
        A = plant_args.disturbance(t, jnp.stack(xs), plant_args.wind)
        return _quadrotor_rhs_parts(xs, u, A, self.params)

    def to_solver_state(self, x):
        return tuple(x[i] for i in range(x.shape[0]))

    def from_solver_state(self, s):
        return jnp.stack(s)


def plant_step(
    solver: diffrax.AbstractSolver,
    plant: AbstractPlant,
    x: Float[Array, " n"],
    u: Float[Array, " m"],
    t0: Float[Array, ""],
    dt: float,
    args: PlantArgs,
    substeps: int = 1,
) -> Float[Array, " n"]:
    """Advance `plant` over one control period with the input `u` held, in `substeps` fixed
    steps of `solver` (diffrax's `solver.step`, in the plant's solver form)."""
    h = dt / substeps
    term = plant.solver_term()
    xs = plant.to_solver_state(x)
    solver_args = (u, args)
    for i in range(substeps):
        ta = t0 + i * h
        tb = ta + h
        state = solver.init(term, ta, tb, xs, solver_args)
        xs, _, _, _, _ = solver.step(term, ta, tb, xs, solver_args, state, made_jump=False)
    return plant.from_solver_state(xs)
