r"""Explicit Runge-Kutta solvers for the plant, as diffrax solvers.

diffrax writes an explicit Runge-Kutta method as a Butcher tableau (`diffrax.AbstractERK`)
and runs its stages in a loop over a stage buffer. For the plant step of the sampled-data
loop (one fixed step per control period, see `plant_step`) that loop is machinery around
four evaluations of the vector field, and its reverse-mode derivative is a loop too. The
solvers here are subclasses of `diffrax.AbstractSolver`, diffrax's extension point for
solvers (its `Euler` is written the same way): the same tableau, its stages written out as
straight-line code, so they plug into `diffeqsolve` and `solver.step` like any diffrax
solver.

For a tableau $(a, b, c)$ and a step $h = t_1 - t_0$ with increments
$k_i = h\,f(t_0 + c_i h,\, y_i)$ (diffrax's `vf_prod` with the control $h$):

$$y_i = y_0 + \sum_{j<i} a_{ij} k_j, \qquad y_1 = y_0 + \sum_i b_i k_i, \qquad
  e = \sum_i b^{err}_i k_i,$$

the operations of diffrax's `AbstractERK` in the same order, so both give the same step up
to rounding (`tests/test_solvers.py`). Only explicit, non-FSAL tableaus are taken; a zero
coefficient is skipped, not multiplied.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

import diffrax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from diffrax import RESULTS

from ._validation import check_choice

__all__ = ["AbstractUnrolledERK", "RK4", "SOLVERS", "UnrolledRK4", "named_solver"]


_rk4_tableau = diffrax.ButcherTableau(
    a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
    b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
    b_error=np.array([1 / 6 - 1.0, 1 / 3, 1 / 3, 1 / 6]),
    c=np.array([0.5, 0.5, 1.0]),
)


class RK4(diffrax.AbstractERK):
    """The classical fourth-order Runge-Kutta method as a diffrax Butcher tableau, stages in
    diffrax's stage loop (diffrax has no built-in classical RK4); its embedded error
    estimate is against explicit Euler. The reference for `UnrolledRK4`."""

    tableau: ClassVar[diffrax.ButcherTableau] = _rk4_tableau
    interpolation_cls: ClassVar = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

    def order(self, terms):
        del terms
        return 4


def _combine(coefficients, y0, ks):
    r"""$y_0 + \sum_j a_j k_j$ over the nonzero coefficients, leaf by leaf; the sum alone
    when `y0` is None (diffrax adds the weighted sum of the increments to $y_0$ too)."""
    pairs = [(float(a), k) for a, k in zip(coefficients, ks, strict=True) if float(a) != 0.0]
    if not pairs:
        return y0 if y0 is not None else jtu.tree_map(jnp.zeros_like, ks[0])

    def weighted(*k_leaves):
        total = pairs[0][0] * k_leaves[0]
        for (a, _), k in zip(pairs[1:], k_leaves[1:], strict=True):
            total = total + a * k
        return total

    total = jtu.tree_map(weighted, *[k for _, k in pairs])
    return total if y0 is None else jtu.tree_map(lambda y, s: y + s, y0, total)


class AbstractUnrolledERK(diffrax.AbstractSolver):
    r"""An explicit Runge-Kutta method from its Butcher tableau with the stages unrolled.

    A subclass sets the class variable `tableau` (a `diffrax.ButcherTableau`, explicit, not
    FSAL, with an embedded error estimate) and implements `order`. `step` returns the new
    state, the embedded error estimate and dense output for diffrax's third-order Hermite
    interpolation (`dense_info` with `y0`, `y1` and the stacked increments `k`), as
    `diffrax.AbstractERK` does; there is no solver state.
    """

    tableau: ClassVar[diffrax.ButcherTableau]
    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        tableau = cls.__dict__.get("tableau")
        if tableau is None:
            return
        if tableau.fsal or tableau.a_diagonal is not None or tableau.b_error is None:
            raise ValueError(
                f"{cls.__name__}.tableau must be explicit, not FSAL, with an error estimate"
            )

    def init(self, terms, t0, t1, y0, args):
        del terms, t0, t1, y0, args
        return None

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump
        tableau = self.tableau
        control = terms.contr(t0, t1)
        h = t1 - t0
        ks = [terms.vf_prod(t0, y0, args, control)]
        for c_i, a_i in zip(tableau.c, tableau.a_lower, strict=True):
            y_i = _combine(a_i, y0, ks)
            ks.append(terms.vf_prod(t0 + float(c_i) * h, y_i, args, control))
        y1 = _combine(tableau.b_sol, y0, ks)
        y_error = _combine(tableau.b_error, None, ks)
        k = jtu.tree_map(lambda *leaves: jnp.stack(leaves), *ks)
        dense_info = dict(y0=y0, y1=y1, k=k)
        return y1, y_error, dense_info, None, RESULTS.successful


class UnrolledRK4(AbstractUnrolledERK):
    """The classical fourth-order Runge-Kutta method (the tableau of `RK4`) with its four
    stages unrolled: the faster one forward (the Monte Carlo engine's by default), the slower
    one in reverse mode. Its two stages at $t_0 + h/2$ evaluate a disturbance that depends on
    time only at the same time, which XLA computes once."""

    tableau: ClassVar[diffrax.ButcherTableau] = _rk4_tableau

    def order(self, terms):
        del terms
        return 4


def _stage_loop_rk4() -> RK4:
    return RK4(scan_kind="bounded")


SOLVERS: dict[str, Callable[[], diffrax.AbstractSolver]] = {
    "rk4": _stage_loop_rk4,
    "unrolled_rk4": UnrolledRK4,
}
"""The plant solvers a study names (``simulation.solver``), each a function returning it:
diffrax's stage loop over the tableau (`RK4(scan_kind="bounded")`, `SimulationConfig`'s
default) and the same tableau unrolled (`UnrolledRK4`)."""


def named_solver(name: str) -> diffrax.AbstractSolver:
    """The solver of `SOLVERS` named `name`; ValueError naming the allowed names otherwise."""
    check_choice("simulation.solver", name, SOLVERS)
    return SOLVERS[name]()
