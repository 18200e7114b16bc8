"""hosmjax: batched, differentiable robustness studies of quadrotor feedback linearization
with a high-order sliding-mode observer (Benallegue, Mokhtari & Fridman, 2006).

Importing the package turns on JAX's float64 mode: sliding-mode observers lose digits in
float32.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from ._controller import ControllerGains, inner_loop, outer_loop, poly_from_poles
from ._dataset import describe, read_dataset, trajectory_dataset, write_dataset
from ._differentiator import LevantDifferentiator, differentiate, standard_gains
from ._disturbances import (
    AbstractDisturbance,
    AerodynamicDrag,
    ConstantDisturbance,
    NoDisturbance,
    StepDisturbance,
    SumDisturbance,
    SwitchedSinusoid,
    paper_force_disturbance,
    paper_moment_disturbance,
)
from ._lie import (
    RELATIVE_DEGREE,
    LieDerivatives,
    decoupling_terms,
    flow_derivatives,
    lie_derivatives,
    lie_terms,
    quadrotor_lie_derivatives,
    relative_degree,
)
from ._model import (
    DISTURBANCE_NAMES,
    INPUT_NAMES,
    OUTPUT_NAMES,
    STATE_NAMES,
    STATE_UNITS,
    QuadrotorParams,
    controls_from_rotor_forces,
    drift,
    euler_rate_matrix,
    euler_rate_matrix_inverse,
    hover_state,
    input_matrix,
    output,
    quadrotor_rhs,
    rotor_forces,
    rotor_matrix,
)
from ._plots import plot_overview, save_figure
from ._observer import HOSMObserver, ObserverState
from ._reconstruction import reconstruct_state
from ._references import AbstractReference, ConstantReference, SmoothReference, time_derivatives
from ._scenarios import (
    PAPER_DEFAULTS,
    SCENARIOS,
    paper_case,
    paper_config,
    paper_loop,
    run_scenarios,
    scenario_disturbance,
    stack_cases,
)
from ._simulation import (
    RK4,
    STATUS_DIVERGED,
    STATUS_NAMES,
    STATUS_NAN,
    STATUS_OK,
    STATUS_SINGULAR,
    STATUS_TILT,
    Case,
    ClosedLoop,
    LoopState,
    PlantArgs,
    Signals,
    SimulationConfig,
    SimulationResult,
    control_step,
    initial_state,
    plant_dynamics,
    plant_step,
    simulate,
    simulate_batch,
    true_output_derivatives,
    wind_process,
)
from ._turbulence import DiscreteDryden, DrydenTurbulence, dryden_sample

__version__ = "0.1.0"

__all__ = [name for name in dir() if not name.startswith("_")]
