"""The small study files of the tests that run whole studies: 3-4 cases of 1 s at dt = 2 ms
under scenario (b), the true mass sampled, no traces logged."""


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
