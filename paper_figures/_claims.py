"""The paper's claims of sections V and VI, each tested by a number computed from the saved
datasets alone (`compute_claims(datasets)`), with a verdict that follows from the number by
the rule stated in the row."""

from __future__ import annotations

import json

import numpy as np

SWITCH_TIMES = (10.0, 20.0, 40.0)
ALPHA = 1.1  # observer bound a4 = a6 of the paper's gains (tuned gains: their alpha_4)
# Estimation-error tolerances per (output, order): about 5-10x the explicit-Euler floor at
# dt = 1e-3 (the j-th estimate runs ahead by ~j dt/2 times the next derivative: ~1e-4 for
# orders 1-2, ~2e-3 for the third derivative, ~1.4e-3 for the yaw rate).
EST_TOL = {0: 1e-5, 1: 1e-3, 2: 1e-3, 3: 1e-2}
PSI_TOL = {0: 1e-5, 1: 1e-2}
TRACK_TOL = 1e-3  # m and rad
REL_TOL = 0.25  # relative RMS error for "follows"
RIPPLE_FACTOR = 2.0  # a channel is "active" if its RMS exceeds 2x the (a) ripple of the estimate
FORCE_SWITCHES = ("b",)  # scenarios whose switches are in forces ((c) switches moments)
# A force's switch puts an impulse into xi (docs/model.md, "Switch-on readings": A jumps in the
# literal reading, A' in both), which the pointwise ground truth xi_d does not contain.
IMPULSE_NOTE = ("; xi_d is pointwise, without the impulse each force switch puts into xi "
                "(A jumps in the literal reading, A' in both)")


def _settle_time(t, err, tol, t_end):
    """First time after which |err| <= tol up to t_end (inf if it never settles)."""
    m = t <= t_end
    t, err = t[m], np.abs(err[m])
    bad = np.nonzero(err > tol)[0]
    if bad.size == 0:
        return float(t[0])
    if bad[-1] == t.size - 1:
        return float("inf")
    return float(t[bad[-1] + 1])


def _tv_per_second(t, f, t0):
    m = t >= t0
    if m.sum() < 2 or not np.all(np.isfinite(f[..., m, :])):
        return float("inf")
    return float(np.abs(np.diff(f[m], axis=0)).sum(axis=0).mean() / (t[m][-1] - t[m][0]))


def _fmt(x, spec=".3g"):
    return "inf" if not np.isfinite(x) else format(x, spec)


def _verdict(n_ok, n):
    if n and n_ok == n:
        return "holds"
    return "holds partly" if n_ok else "does not hold"


def compute_claims(datasets: dict) -> list[dict]:
    """Rows ``{"claim", "test", "number", "values", "rule", "verdict"}`` from the batches
    of `paper_figures._simulate.BATCHES`."""
    m = datasets["main"]
    t = m.time.values
    T = float(t[-1])
    t_first = min(SWITCH_TIMES[0], T)
    t_tr = min(5.0, 0.5 * T)  # end of the initial transient
    cases = list(m.case.values)
    alpha = _position_alpha(m)
    rows = []

    # 1. estimation errors vanish in finite time ------------------------------------------
    # from every sampling step (the ``estimation_fullrate`` batch, up to the first switch)
    est = datasets["estimation_fullrate"]
    err = (est.estimate - est.true_derivative).transpose("case", "time", "order", "output").values
    t_est = est.time.values
    e_cases = list(est.case.values)
    for case in ("a-literal", "a-literal-noisy"):
        ci = e_cases.index(case)
        settle, n_ok, n, floor = {}, 0, 0, []
        late = (t_est >= t_tr) & (t_est <= t_first)
        for oi, o in enumerate(m.output.values):
            tols = PSI_TOL if o == "psi" else EST_TOL
            for k, tol in tols.items():
                ts = _settle_time(t_est, err[ci, :, k, oi], tol, t_first)
                settle[f"{o}^({k})"] = ts
                n += 1
                n_ok += ts < t_tr
                if late.any() and np.sqrt(np.mean(err[ci, late, k, oi] ** 2)) > tol:
                    floor.append(f"{o}^({k})")
        worst = max(settle.values())
        # with measurement noise some errors' RMS after the transient lies above the
        # noise-free tolerance: those never settle, whatever the observer does
        floor_note = (f"; RMS error over [{t_tr:g}, {t_first:g}] s above the tolerance (the "
                      f"noise floor): {', '.join(floor)}" if floor else "")
        rows.append(
            dict(
                claim="estimation errors vanish in finite time",
                test=f"{case}: time each estimated derivative enters and stays within its "
                f"tolerance up to {t_first:g} s, at every step (tol {EST_TOL} for x0, y0, z0; "
                f"{PSI_TOL} for psi, ~5-10x the Euler floor){floor_note}",
                number=f"latest settling {_fmt(worst)} s; {n_ok}/{n} settle before {t_tr:g} s",
                values=settle,
                rule=f"holds if all {n} settle before {t_tr:g} s, partly if some do, "
                "otherwise does not hold",
                verdict=_verdict(n_ok, n),
            )
        )

    # 2. tracking errors vanish after a finite time ----------------------------------------
    te = m.tracking_error.transpose("case", "time", "output").values
    w_end = t >= max(T - 10.0, t_tr)
    for case in [c for c in cases if not c.endswith("noisy")] + ["a-literal-noisy"]:
        ci = cases.index(case)
        peak_end = float(np.abs(te[ci, w_end]).max())
        after = t >= min(SWITCH_TIMES[0], t_tr) if T > SWITCH_TIMES[0] else w_end
        peak_after = float(np.abs(te[ci, after]).max())
        ok = peak_end < TRACK_TOL
        rows.append(
            dict(
                claim="tracking errors vanish after a finite time",
                test=f"{case}: peak |e| (x0, y0, z0 in m, psi in rad) over the last "
                f"[{t[w_end][0]:.0f}, {T:.0f}] s; peak after {t[after][0]:.0f} s for context",
                number=f"{_fmt(peak_end)} (last window); {_fmt(peak_after)} (after "
                f"{t[after][0]:.0f} s)",
                values={"peak_last_window": peak_end, "peak_after": peak_after},
                rule=f"holds if the last-window peak < {TRACK_TOL:g}, otherwise does not hold",
                verdict="holds" if ok else "does not hold",
            )
        )

    # 3. estimated disturbances follow the computed ones ----------------------------------
    # from every sampling step (the ``disturbance_fullrate`` batch): RMS values over time
    full = datasets["disturbance_fullrate"]
    de = full.disturbance_estimate.transpose("case", "time", "output").values
    ld = full.lumped_disturbance.transpose("case", "time", "output").values
    t_full = full.time.values
    d_cases = list(full.case.values)
    w = t_full >= t_tr
    ia_d = d_cases.index("a-literal")
    ripple = np.sqrt(np.mean((de[ia_d, w] - ld[ia_d, w]) ** 2, axis=0))
    for case in ("b-literal", "b-delayed", "c-literal", "c-delayed"):
        ci = d_cases.index(case)
        rms_err = np.sqrt(np.mean((de[ci, w] - ld[ci, w]) ** 2, axis=0))
        rms_true = np.sqrt(np.mean(ld[ci, w] ** 2, axis=0))
        rel = rms_err / np.maximum(rms_true, 1e-300)
        active = rms_true > RIPPLE_FACTOR * ripple
        vals = {str(o): float(r) for o, r in zip(m.output.values, rel, strict=True)}
        act = [str(o) for o, a in zip(m.output.values, active, strict=True) if a]
        n_ok = int(sum(rel[i] < REL_TOL for i in range(4) if active[i]))
        rows.append(
            dict(
                claim="estimated disturbances follow the computed ones",
                test=f"{case}: RMS(zf - xi_d) / RMS(xi_d) over every step of t >= {t_tr:g} s "
                "per channel "
                f"(xi_d: lumped ground truth y^(r) - v); active channels (RMS(xi_d) > "
                f"{RIPPLE_FACTOR:g}x the estimate's ripple in (a), "
                f"{_fmt(float(ripple.max()), '.2g')}): {', '.join(act) or 'none'}"
                + (IMPULSE_NOTE + ", so the error includes the observer's re-convergence after "
                   "each switch" if case[0] in FORCE_SWITCHES else ""),
                number=", ".join(f"{k} {_fmt(v, '.2f')}" for k, v in vals.items()),
                values={**vals, "active": act},
                rule=f"holds if every active channel < {REL_TOL:g}, partly if some, "
                "does not hold if none; not testable without an active channel",
                verdict=_verdict(n_ok, len(act)) if act else "not testable",
            )
        )
    # observer bound after each switch
    for case in ("b-literal", "b-delayed", "c-literal", "c-delayed"):
        ci = d_cases.index(case)
        fr = {}
        for ts in SWITCH_TIMES:
            win = (t_full >= ts) & (t_full < ts + 5.0)
            if win.sum() == 0:
                continue
            fr[f"{ts:g} s"] = float((np.abs(ld[ci, win, :3]).max(axis=1) > alpha).mean())
        if not fr:
            continue
        worst = max(fr.values())
        rows.append(
            dict(
                claim="estimated disturbances follow the computed ones (premise |xi| < alpha)",
                test=f"{case}: fraction of the 5 s after each switch with max_k |xi_d,k| > "
                f"alpha = {alpha:g}"
                + (IMPULSE_NOTE + ": the premise fails at each switch instant in both "
                   "readings, and the fraction is the time outside after it"
                   if case[0] in FORCE_SWITCHES else ""),
                number=", ".join(f"{k}: {v:.3f}" for k, v in fr.items()),
                values=fr,
                rule="on the pointwise xi_d: holds if 0 everywhere, partly if < 0.5, otherwise "
                "does not hold",
                verdict="holds"
                if worst == 0
                else ("holds partly" if worst < 0.5 else "does not hold"),
            )
        )

    # 4. more sensitive to moments than to forces -----------------------------------------
    # from every sampling step (the ``disturbance_fullrate`` batch): the rotor forces chatter
    # at about 250 Hz, and their peak excursion falls between the main batch's samples
    F = full.rotor_forces.transpose("case", "time", "rotor").values
    te_full = full.tracking_error.transpose("case", "time", "output").values
    ia = d_cases.index("a-literal")
    after = t_full >= (SWITCH_TIMES[0] if T > SWITCH_TIMES[0] else t_tr)
    n_ok, n, vals = 0, 0, {}
    for reading in ("literal", "delayed"):
        ib, ic = d_cases.index(f"b-{reading}"), d_cases.index(f"c-{reading}")
        eb = float(np.abs(te_full[ib, after, :3] - te_full[ia, after, :3]).max())
        ec = float(np.abs(te_full[ic, after, :3] - te_full[ia, after, :3]).max())
        fb = float(np.abs(F[ib, after] - F[ia, after]).max())
        fc = float(np.abs(F[ic, after] - F[ia, after]).max())
        vals[reading] = {"e_b": eb, "e_c": ec, "F_b": fb, "F_c": fc}
        n += 1
        n_ok += ec > eb
    rows.append(
        dict(
            claim="the loop is more sensitive to moment than to force disturbances",
            test="disturbance-induced peak position error max|e_s - e_a| [m] and rotor-force "
            "excursion max|F_s - F_a| [N] after 10 s at every step, (b) vs (c) at the paper's "
            "amplitudes "
            "(2 N forces; 0.09, 0.01, 0.2 N m moments, i.e. 0.9, 0.1 and 4 N of equivalent "
            "rotor-force difference at d = 0.1 m, C = 0.05 m)",
            number="; ".join(
                f"{r}: e_b {_fmt(v['e_b'])}, e_c {_fmt(v['e_c'])}, F_b {_fmt(v['F_b'])}, "
                f"F_c {_fmt(v['F_c'])}"
                for r, v in vals.items()
            ),
            values=vals,
            rule="holds if e_c > e_b in both readings, partly in one, otherwise does not hold; "
            "not testable on a horizon that ends before the first switch",
            verdict=_verdict(n_ok, n) if T > SWITCH_TIMES[0] else "not testable",
        )
    )

    # 5. high-order sliding modes avoid excessive chattering -------------------------------
    tv = {}
    for batch in ("hosm_fullrate", "hosm_nocomp_fullrate", "fd_fullrate"):
        d = datasets[batch]
        tf = d.time.values
        t0 = 0.5 * float(tf[-1])
        for ci, case in enumerate(d.case.values):
            f = d.rotor_forces.transpose("case", "time", "rotor").values[ci]
            ft = float(d.fail_time.values[ci])
            tv[f"{batch}/{case}"] = (
                _tv_per_second(tf, f, t0) if not np.isfinite(ft) else float("inf")
            )
    # both HOSM loops against the baseline: with compensation (the paper's design) and
    # without (like the baseline, which has no disturbance estimate to compensate with)
    n_ok, n = 0, 0
    for loop in ("hosm_fullrate", "hosm_nocomp_fullrate"):
        for case in ("a-literal", "a-literal-noisy"):
            n += 1
            n_ok += tv[f"{loop}/{case}"] < tv[f"fd_fullrate/{case}"]
    fd_fail = {
        str(c): float(v)
        for c, v in zip(datasets["fd_fullrate"].case.values,
                        datasets["fd_fullrate"].fail_time.values, strict=True)
    }  # fmt: skip
    rows.append(
        dict(
            claim="high-order sliding modes avoid excessive chattering",
            test="total variation per second of the rotor forces (mean over F1..F4) at the full "
            "sampling rate (log every step) over the second half of a "
            f"{float(datasets['hosm_fullrate'].time.values[-1]) + 1e-3:.0f} s run of (a): HOSM "
            "loop, HOSM without compensation, finite-difference baseline (no compensation); "
            "noise-free and with 1e-4 m / 1e-4 rad measurement noise (inf: the loop failed)",
            number="; ".join(f"{k} {_fmt(v)} N/s" for k, v in tv.items())
            + "; FD fail time "
            + ", ".join(f"{k} {_fmt(v)} s" for k, v in fd_fail.items()),
            values={"tv": tv, "fd_fail_time": fd_fail},
            rule="holds if the TV of both HOSM loops (with and without compensation) is below "
            "the baseline's both without and with noise, partly if in some of these four "
            "comparisons, otherwise does not hold",
            verdict=_verdict(n_ok, n),
        )
    )
    return rows


def _position_alpha(m) -> float:
    """The observer bound alpha_4 of the position channels the batch ran with."""
    if m.attrs.get("gains"):
        return float(json.loads(m.attrs["gains"])["alpha"][0])
    return ALPHA


def gains_note(gains: dict | None) -> str:
    """A sentence saying which gains the figures and the claims were computed with
    (`gains`: a record with ``source``, as `paper_figures._simulate.batch_gains` returns)."""
    if gains is None:
        return ("Gains: the paper's (gamma = (3, 2.5, 1.5, 1.5), alpha = (1.1, 1.1), "
                "closed-loop poles at -5).")  # fmt: skip
    from hosmjax import describe_gains

    return (
        f"**Tuned gains, not the paper's**: every loop (and the finite-difference baseline's "
        f"controller) ran with the gains of `{gains.get('source') or '?'}`: "
        f"{describe_gains(gains)}."
    )


def claims_table(rows: list[dict]) -> list[str]:
    """The Markdown lines of the claims table (header and one row per claim)."""
    lines = ["| claim | test | number | rule | verdict |", "|---|---|---|---|---|"]
    for r in rows:
        cells = [r["claim"], r["test"], r["number"], r["rule"], f"**{r['verdict']}**"]
        lines.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    return lines


def claims_markdown(rows: list[dict], gains: dict | None = None) -> str:
    """The claims table in Markdown, with the rows' numbers embedded as JSON at the end;
    `gains` (a gains record, None for the paper's) is named under the title."""
    lines = [
        "# The paper's claims, checked in numbers",
        "",
        gains_note(gains),
        "",
        *claims_table(rows),
    ]
    lines += [
        "",
        "Computed by `paper_figures._claims.compute_claims` from the datasets in `data/`.",
        "",
        "<!-- claims-json",
        json.dumps([{"claim": r["claim"], "values": r["values"], "verdict": r["verdict"]}
                    for r in rows], default=float),
        "-->",
        "",
    ]  # fmt: skip
    return "\n".join(lines)


def parse_claims_json(text: str) -> list[dict]:
    """The JSON rows embedded by `claims_markdown`."""
    start = text.index("<!-- claims-json") + len("<!-- claims-json")
    return json.loads(text[start : text.index("-->", start)])
