"""``paper_figures/FIGURES.md``: the README section embedding the figures and the claims."""

from __future__ import annotations

from pathlib import Path

from ._draw import CAPTIONS

FIGURE_NOTES = {
    "fig03": "reference of scenario (a) and the response (the paper gives no reference; "
    "this one is the library's choice).",
    "fig04": "|estimate - true| of every output derivative, noise-free and with noise.",
    "fig05": "true and estimated $x_0$, $x_0'$, $x_0''$, $x_0'''$ under (b), literal reading "
    "(the paper's text shows figures 5 to 11 under (b)).",
    "fig06": "the same for $y_0$.",
    "fig07": "the same for $z_0$.",
    "fig08": "missing from the extraction; $\\psi$ under (b) is the natural reading.",
    "fig09": "left: literal switch-on (the paper's default); right: delayed.",
    "fig10": "chattering drawn as a band per bin from the minimum and maximum over every "
    "sampling step (the samples logged every 10 ms see the 250 Hz chattering "
    "stroboscopically); inset: the logged samples and the band of the 10 steps after each.",
    "fig11": "estimate (filtered injections) against the lumped ground truth "
    "$\\xi_d = y^{(r)} - v$; the band as in Fig. 10.",
    "fig12": "as Fig. 10, under (c).",
    "fig13": "as Fig. 11, under (c).",
}


def _open_choices() -> str:
    from hosmjax import _scenarios

    lines = [ln for ln in (_scenarios.__doc__ or "").splitlines() if ln.startswith("|")]
    return "\n".join(lines)


def write_figures_md(rows: list[dict], path: Path, gains: dict | None = None) -> Path:
    """Write the section; `gains` (a gains record, None for the paper's) is named first."""
    from ._claims import claims_table, gains_note

    md = [
        "## The paper's figures (section V)",
        "",
        *([gains_note(gains), ""] if gains is not None else []),
        "Reproduced with `make figures` (`python -m paper_figures --out paper_figures/out "
        "--readme-copies --force`; without `--readme-copies`, and in `hosmjax figures`, "
        "nothing is written outside `--out`): "
        "the simulations run as six vmapped batches (the HOSM loop on scenarios (a), (b), (c) "
        "in the literal reading, (b), (c) in the delayed reading and (a), (b), (c) with "
        "measurement noise; logged at every step for the chattering measure, the HOSM "
        "loop with and without disturbance compensation and the finite-difference baseline; "
        "and, logged at every step because the samples every 10 steps alias the chattering, "
        "the noise-free cases of the first batch for the disturbance estimate's RMS error and "
        "(a) up to the first switch for the estimation errors' settling times). "
        "Each figure's data is saved next to it as netCDF (`figNN.nc`); "
        "`python -m paper_figures --out paper_figures/out --redraw` redraws without "
        "simulating.",
        "",
        "### What the paper leaves open, and what is chosen",
        "",
        "The paper gives neither the reference trajectories, the initial conditions, the "
        "horizon, the step, the disturbance filter nor the rotor moment factor $C$; "
        '"switched on" is ambiguous. The choices (from `hosmjax/_scenarios.py`):',
        "",
        _open_choices(),
        "",
        'Scenarios (b) and (c) are shown in both readings of "switched on": literal '
        "($A = a \\sin 0.1t$ for $t \\ge t_k$, which jumps at the switch and drives the lumped "
        "disturbance outside the observer bound $\\alpha = 1.1$ for a while) and delayed "
        "($A = a \\sin 0.1(t - t_k)$, starting from zero).",
        "",
        "### Figures",
        "",
    ]
    for n, cap in CAPTIONS.items():
        md += [f"**{cap.replace('$', '$')}** - {FIGURE_NOTES[n]}", "",
               f"![{n}](paper_figures/figures/{n}.png)", ""]  # fmt: skip
    md += [
        "### The paper's claims, checked in numbers",
        "",
        "Each verdict follows from the number by the rule in its row "
        "(`paper_figures/_claims.py`; the report of a run is `paper_figures/out/claims.md`).",
        "",
        *claims_table(rows),
        "",
    ]
    path.write_text("\n".join(md))
    return path
