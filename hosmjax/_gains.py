r"""Tunable gains of the observer and the controller, and their records (gains files).

The tuned design is a `TunableGains` pytree in unconstrained coordinates, so that every
candidate is admissible by construction:

$$\gamma = e^{g},\quad \alpha = e^{a},\quad T_f = e^{\tau},\quad
\lambda = \texttt{hurwitz\_coefficients}(e^{\rho}),$$

the controller's gains $\lambda$ being the coefficients of the monic closed-loop polynomial
whose Routh continued-fraction parameters are $e^{\rho}$: every candidate is Hurwitz, and
every Hurwitz polynomial is reached. Parameterised by its poles instead, the paper's repeated
pole at $-5$ would be a point of symmetry: the objective's gradient is the same for every
pole there and no gradient step can split them, while the coefficients' Routh parameters have
no such point. The gains are shared by the $x$, $y$, $z$ axes (the paper's design,
`TunableGains.paper()`), or held per axis (`TunableGains.per_axis()`): then each position
axis has its own $(\gamma_1, \gamma_2, \gamma_3, \alpha_4)$ and polynomial, and each channel
$x, y, z, \psi$ its own filter time constant. Which gains are tuned and which are frozen is a
boolean pytree of the same structure (`tune_mask`, for `eqx.partition`).

A gains record (`TunableGains.to_dict`, a gains file of `save_gains`) holds plain values:
`gamma` $(\gamma_1, \gamma_2, \gamma_3, \gamma_4)$, `alpha` $(\alpha_4, \alpha_6)$,
`filter_time_constant` [s], `lambda_position`, `lambda_yaw` (the controller's gains, lowest
order first) and, for reading, `position_poles`, `yaw_poles` (the closed-loop poles: numbers,
or `[re, im]` pairs where complex). A record with poles and no lambdas (the earlier form of
the files) is read too. A per-axis value is an object with the keys ``"x", "y", "z", "psi"``
(for `gamma`, `alpha`, `filter_time_constant`) or ``"x", "y", "z"`` (for `lambda_position`,
`position_poles`) in place of the shared list.
"""

from __future__ import annotations

import json
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._controller import (
    ControllerGains,
    FeedbackLinearization,
    hurwitz_coefficients,
    poly_from_poles,
    routh_parameters,
)
from ._observer import HOSMObserver
from ._simulation import ClosedLoop
from ._validation import check_range

AXES = ("x", "y", "z")
CHANNELS = ("x", "y", "z", "psi")
TUNABLE = ("gamma", "alpha", "filter_time_constant", "position_poles", "yaw_poles")
"""The groups of gains that `tune_mask` (and a tuning file's `tune`) can tune; the poles are
those of the closed-loop polynomials, tuned through their Routh parameters."""
RECORD_KEYS = ("gamma", "alpha", "filter_time_constant", "lambda_position", "lambda_yaw",
               "position_poles", "yaw_poles", "source")  # fmt: skip
"""The keys a gains record may hold."""
LOOP_GAINS_KEYS = ("position_gains", "yaw_gains", "filter_time_constant", "lambda_position",
                   "lambda_yaw")  # fmt: skip
"""The per-case values a closed loop takes from a gains record (`loop_gains`)."""
LOOP_GAINS_SHAPES = {"position_gains": (3, 4), "yaw_gains": (2,), "filter_time_constant": (4,),
                     "lambda_position": (3, 4), "lambda_yaw": (2,)}  # fmt: skip


def _log(x) -> Array:
    return jnp.log(jnp.asarray(x, jnp.float64))


def poles_to_gains(poles: ArrayLike) -> np.ndarray:
    r"""Coefficients $(c_0, \dots, c_{n-1})$, lowest order first, of the monic
    $\prod_i (s - p_i)$, row by row (complex poles in conjugate pairs): `poly_from_poles`
    of every row, as NumPy."""
    p = np.asarray(poles)
    rows = p.reshape(-1, p.shape[-1])
    return np.stack([np.asarray(poly_from_poles(row)) for row in rows]).reshape(p.shape)


def _poles(lam: np.ndarray):
    """The roots of the monic polynomial of `lam` (lowest order first), sorted, as plain
    values: numbers where real, `[re, im]` pairs where complex."""
    roots = np.roots(np.concatenate([[1.0], np.asarray(lam, np.float64)[::-1]]))
    roots = sorted(roots, key=lambda r: (r.real, r.imag))
    scale = max(1.0, max(abs(r) for r in roots))
    return [float(r.real) if abs(r.imag) <= 1e-9 * scale else [float(r.real), float(r.imag)]
            for r in roots]  # fmt: skip


class TunableGains(eqx.Module):
    r"""Observer and controller gains in unconstrained coordinates (module docstring).

    Build with `TunableGains.paper()`, `TunableGains.from_values(...)` or, from either,
    `.per_axis()`; read back with the properties or `to_dict`. $A$ is 1 (gains shared by the
    position axes) or 3 (per axis $x, y, z$); $F$ is 1 (one filter time constant) or 4 (per
    channel $x, y, z, \psi$).

    - `log_gamma` $(A, 3)$: $\log(\gamma_1, \gamma_2, \gamma_3)$ of the position axes;
      `log_gamma_yaw` $\log\gamma_4$.
    - `log_alpha` $(A,)$: $\log\alpha_4$; `log_alpha_yaw` $\log\alpha_6$.
    - `log_filter_time_constant` $(F,)$: $\log T_f$ [s].
    - `log_position_routh` $(A, 4)$, `log_yaw_routh` (2,): the logs of the Routh parameters of
      the closed-loop polynomials (`hurwitz_coefficients`).
    """

    log_gamma: Float[Array, "A 3"]
    log_gamma_yaw: Float[Array, ""]
    log_alpha: Float[Array, " A"]
    log_alpha_yaw: Float[Array, ""]
    log_filter_time_constant: Float[Array, " F"]
    log_position_routh: Float[Array, "A 4"]
    log_yaw_routh: Float[Array, "2"]

    def __check_init__(self):
        a = np.shape(self.log_gamma)[-2:-1]
        if a not in ((1,), (3,)) or np.shape(self.log_position_routh)[-2:] != (*a, 4):
            raise ValueError(
                "TunableGains: the position gains and controller must be shared (1 row) or per "
                f"axis (3 rows); got log_gamma {np.shape(self.log_gamma)}, log_position_routh "
                f"{np.shape(self.log_position_routh)}"
            )
        if np.shape(self.log_filter_time_constant)[-1:] not in ((1,), (4,)):
            raise ValueError("TunableGains.log_filter_time_constant must have 1 or 4 entries")

    @classmethod
    def from_values(
        cls,
        gamma: ArrayLike = (3.0, 2.5, 1.5, 1.5),
        alpha: ArrayLike = (1.1, 1.1),
        filter_time_constant: ArrayLike = 0.05,
        position_poles: ArrayLike = (-5.0,) * 4,
        yaw_poles: ArrayLike = (-5.0,) * 2,
        *,
        lambda_position: ArrayLike | None = None,
        lambda_yaw: ArrayLike | None = None,
    ) -> TunableGains:
        r"""Shared gains from positive values and the closed-loop poles (negative real parts,
        complex ones in conjugate pairs) or, in their place, the controller gains
        `lambda_position` (4,), `lambda_yaw` (2,) of Hurwitz polynomials; ValueError naming the
        field otherwise. `gamma` (4,), `alpha` (2,), `filter_time_constant` a scalar (or 4
        values, per channel). Per-axis gains: `per_axis` or `from_dict`."""
        check_range("gamma", gamma, low=0.0)
        check_range("alpha", alpha, low=0.0)
        check_range("filter_time_constant", filter_time_constant, low=0.0)
        g = np.asarray(gamma, np.float64)
        a = np.asarray(alpha, np.float64)
        tf = np.asarray(filter_time_constant, np.float64)
        for name, v, shape in (("gamma", g, (4,)), ("alpha", a, (2,))):
            if v.shape != shape:
                raise ValueError(f"{name} must have {shape[0]} entries; got shape {v.shape}")
        if tf.shape not in ((), (1,), (4,)):
            raise ValueError(
                f"filter_time_constant must be a scalar or have 4 entries; got {tf.shape}"
            )
        lam_p = _lambda("position", position_poles, lambda_position, 4)
        lam_y = _lambda("yaw", yaw_poles, lambda_yaw, 2)
        return cls(
            log_gamma=_log(g[None, :3]),
            log_gamma_yaw=_log(g[3]),
            log_alpha=_log(a[:1]),
            log_alpha_yaw=_log(a[1]),
            log_filter_time_constant=_log(np.atleast_1d(tf)),
            log_position_routh=_log(routh_parameters(lam_p[None], "lambda_position")),
            log_yaw_routh=_log(routh_parameters(lam_y, "lambda_yaw")),
        )

    @classmethod
    def paper(cls) -> TunableGains:
        """The paper's gains: $\\gamma = (3, 2.5, 1.5, 1.5)$, $\\alpha = 1.1$, poles at -5, and
        the filter time constant 0.05 s."""
        return cls.from_values()

    @property
    def is_per_axis(self) -> bool:
        """Whether the position axes have gains of their own."""
        return np.shape(self.log_gamma)[-2] == 3

    def per_axis(self) -> TunableGains:
        """The same gains held per position axis and per filter channel (each a tunable value
        of its own)."""
        return TunableGains(
            log_gamma=jnp.broadcast_to(self.log_gamma, (3, 3)),
            log_gamma_yaw=self.log_gamma_yaw,
            log_alpha=jnp.broadcast_to(self.log_alpha, (3,)),
            log_alpha_yaw=self.log_alpha_yaw,
            log_filter_time_constant=jnp.broadcast_to(self.log_filter_time_constant, (4,)),
            log_position_routh=jnp.broadcast_to(self.log_position_routh, (3, 4)),
            log_yaw_routh=self.log_yaw_routh,
        )

    @property
    def position_gains(self) -> Float[Array, "3 4"]:
        r"""Rows $x, y, z$: $(\gamma_1, \gamma_2, \gamma_3, \alpha_4)$ (`HOSMObserver`)."""
        row = jnp.concatenate([jnp.exp(self.log_gamma), jnp.exp(self.log_alpha)[..., None]], -1)
        return jnp.broadcast_to(row, (3, 4))

    @property
    def yaw_gains(self) -> Float[Array, "2"]:
        r"""$(\gamma_4, \alpha_6)$."""
        return jnp.stack([jnp.exp(self.log_gamma_yaw), jnp.exp(self.log_alpha_yaw)])

    @property
    def filter_time_constant(self) -> Float[Array, "4"]:
        """Per channel $x, y, z, \\psi$ [s]."""
        return jnp.broadcast_to(jnp.exp(self.log_filter_time_constant), (4,))

    @property
    def lambda_position(self) -> Float[Array, "A 4"]:
        r"""$(\lambda_0, \dots, \lambda_3)$, one row per axis (or one shared row)."""
        return hurwitz_coefficients(jnp.exp(self.log_position_routh))

    @property
    def lambda_yaw(self) -> Float[Array, "2"]:
        r"""$(\lambda_4, \lambda_5)$."""
        return hurwitz_coefficients(jnp.exp(self.log_yaw_routh))

    def controller(self) -> ControllerGains:
        """The controller gains $\\lambda$ (per axis when the position gains are)."""
        lam = self.lambda_position
        return ControllerGains(position=lam if self.is_per_axis else lam[0], yaw=self.lambda_yaw)

    def observer(self, like: HOSMObserver, smoothing: float = 0.0,
                 smoothing_mode: str = "relative") -> HOSMObserver:  # fmt: skip
        """`like` (its Lipschitz constants and discretization) with these gains."""
        return HOSMObserver(
            lipschitz=like.lipschitz,
            filter_time_constant=self.filter_time_constant,
            discretization=like.discretization,
            smoothing=smoothing,
            smoothing_mode=smoothing_mode,
            position_gains=self.position_gains,
            yaw_gains=self.yaw_gains,
        )

    def apply(self, loop: ClosedLoop, smoothing: float = 0.0,
              smoothing_mode: str = "relative") -> ClosedLoop:  # fmt: skip
        """`loop` with these gains (and the observer's smoothing, 0 for the exact loop). The
        controller's gains always (the loop's controller must be the paper's
        `FeedbackLinearization`); the observer's where the loop's derivative source is the
        paper's observer (`HOSMObserver`), while another source is kept as it is."""
        _check_paper_controller(loop)
        if not isinstance(loop.observer, HOSMObserver):
            return eqx.tree_at(lambda lp: lp.controller.gains, loop, self.controller())
        observer = self.observer(loop.observer, smoothing, smoothing_mode)
        return eqx.tree_at(lambda lp: (lp.controller.gains, lp.observer), loop,
                           (self.controller(), observer))  # fmt: skip

    def to_dict(self) -> dict:
        """Plain values (JSON): gains, filter constant, the controller's lambdas and, for
        reading, the closed-loop poles; a per-axis value as an object keyed by axis (module
        docstring)."""
        pos = np.asarray(self.position_gains)
        yaw = np.asarray(self.yaw_gains)
        tf = np.asarray(jnp.exp(self.log_filter_time_constant))
        lam = np.asarray(self.lambda_position)
        lam_y = np.asarray(self.lambda_yaw)
        if self.is_per_axis:
            gamma = {ax: pos[i, :3].tolist() for i, ax in enumerate(AXES)}
            gamma["psi"] = [float(yaw[0])]
            alpha = {**{ax: float(pos[i, 3]) for i, ax in enumerate(AXES)}, "psi": float(yaw[1])}
            lambda_position = {ax: lam[i].tolist() for i, ax in enumerate(AXES)}
            position_poles = {ax: _poles(lam[i]) for i, ax in enumerate(AXES)}
        else:
            gamma = [*pos[0, :3].tolist(), float(yaw[0])]
            alpha = [float(pos[0, 3]), float(yaw[1])]
            lambda_position, position_poles = lam[0].tolist(), _poles(lam[0])
        filt = (float(tf[0]) if tf.size == 1
                else {ch: float(v) for ch, v in zip(CHANNELS, tf, strict=True)})  # fmt: skip
        return {
            "gamma": gamma,
            "alpha": alpha,
            "filter_time_constant": filt,
            "lambda_position": lambda_position,
            "lambda_yaw": lam_y.tolist(),
            "position_poles": position_poles,
            "yaw_poles": _poles(lam_y),
        }

    @classmethod
    def from_dict(cls, d: dict, where: str = "gains") -> TunableGains:
        """Inverse of `to_dict`. ValueError naming the key for an unknown or missing key, a
        wrong shape, a value out of range, a controller that is not Hurwitz, or lambdas and
        poles that disagree (the lambdas are the controller's gains; the poles are written for
        reading: edit one and drop the other)."""
        if not isinstance(d, dict):
            raise ValueError(f"{where} must be a JSON object")
        unknown = sorted(set(d) - set(RECORD_KEYS))
        if unknown:
            raise ValueError(f"{where}: unknown keys {unknown}; allowed: {list(RECORD_KEYS)}")
        missing = [k for k in ("gamma", "alpha", "filter_time_constant") if k not in d]
        for ax in ("position", "yaw"):
            if f"lambda_{ax}" not in d and f"{ax}_poles" not in d:
                missing.append(f"lambda_{ax} (or {ax}_poles)")
        if missing:
            raise ValueError(f"{where} lacks the keys {missing}")

        def vec(name, v, n):
            try:
                arr = np.asarray(v, np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"{where}.{name} must hold numbers; got {v!r}") from None
            arr = arr.reshape(-1) if arr.ndim == 0 and n == 1 else arr
            if arr.shape != (n,):
                raise ValueError(f"{where}.{name} must have {n} entries; got {v!r}")
            return arr

        def axes(name, v, keys):
            if not isinstance(v, dict):
                return None
            if sorted(v) != sorted(keys):
                raise ValueError(f"{where}.{name}: a per-axis value needs the keys {list(keys)}")
            return v

        def controller(ax, n, keys):
            """The lambdas of `ax` (rows per axis when per axis), from the lambdas or poles."""
            lam_key, pole_key = f"lambda_{ax}", f"{ax}_poles"
            src = lam_key if lam_key in d else pole_key
            v = d[src]
            per = axes(src, v, keys) is not None if keys else False
            items = [(f"{src}.{k}", v[k]) for k in keys] if per else [(src, v)]
            rows = []
            for name, x in items:
                rows.append(vec(name, x, n) if src == lam_key else _from_poles(where, name, x, n))
            lam = np.stack(rows)
            if src == lam_key and pole_key in d:  # both given: they must agree
                pv = d[pole_key]
                pitems = [pv[k] for k in keys] if per and isinstance(pv, dict) else [pv]
                other = np.stack([_from_poles(where, pole_key, x, n) for x in pitems])
                if other.shape != lam.shape or not np.allclose(other, lam, rtol=1e-6, atol=1e-9):
                    raise ValueError(
                        f"{where}.{lam_key} is not the polynomial of {pole_key} (the lambdas are "
                        f"the controller's gains, the poles are written for reading: edit one "
                        f"and drop the other)"
                    )
            return lam

        gamma, alpha = d["gamma"], d["alpha"]
        if axes("gamma", gamma, CHANNELS) is not None:
            g_pos = np.stack([vec(f"gamma.{ax}", gamma[ax], 3) for ax in AXES])
            g_yaw = vec("gamma.psi", gamma["psi"], 1)[0]
        else:
            g = vec("gamma", gamma, 4)
            g_pos, g_yaw = g[None, :3], g[3]
        if axes("alpha", alpha, CHANNELS) is not None:
            a_pos = np.concatenate([vec(f"alpha.{ax}", alpha[ax], 1) for ax in AXES])
            a_yaw = vec("alpha.psi", alpha["psi"], 1)[0]
        else:
            a = vec("alpha", alpha, 2)
            a_pos, a_yaw = a[:1], a[1]
        filt = d["filter_time_constant"]
        if axes("filter_time_constant", filt, CHANNELS) is not None:
            tf = np.concatenate([vec(f"filter_time_constant.{c}", filt[c], 1) for c in CHANNELS])
        else:
            tf = vec("filter_time_constant", filt, 1)
        lam_p = controller("position", 4, AXES)
        lam_y = controller("yaw", 2, ())[0]
        if 3 in (g_pos.shape[0], a_pos.shape[0], lam_p.shape[0]):  # per axis: every row
            g_pos = np.broadcast_to(g_pos, (3, 3))
            a_pos = np.broadcast_to(a_pos, (3,))
            lam_p = np.broadcast_to(lam_p, (3, 4))
        for name, v in (("gamma", g_pos), ("gamma", g_yaw), ("alpha", a_pos), ("alpha", a_yaw),
                        ("filter_time_constant", tf)):  # fmt: skip
            check_range(f"{where}.{name}", v, low=0.0)
        return cls(
            log_gamma=_log(g_pos), log_gamma_yaw=_log(g_yaw), log_alpha=_log(a_pos),
            log_alpha_yaw=_log(a_yaw), log_filter_time_constant=_log(tf),
            log_position_routh=_log(routh_parameters(lam_p, f"{where}.lambda_position")),
            log_yaw_routh=_log(routh_parameters(lam_y, f"{where}.lambda_yaw")),
        )  # fmt: skip


def _from_poles(where, name, value, n) -> np.ndarray:
    """The lambdas of poles given as numbers or `[re, im]` pairs (conjugates included)."""
    try:
        items = list(value)
    except TypeError:
        raise ValueError(f"{where}.{name} must be a list of {n} poles; got {value!r}") from None
    poles = []
    for p in items:
        if isinstance(p, (list, tuple)) and len(p) == 2:
            poles.append(complex(float(p[0]), float(p[1])))
        elif isinstance(p, (int, float)) and not isinstance(p, bool):
            poles.append(complex(float(p), 0.0))
        else:
            raise ValueError(f"{where}.{name}: a pole is a number or an [re, im] pair; got {p!r}")
    if len(poles) != n:
        raise ValueError(f"{where}.{name} must have {n} poles; got {len(poles)}")
    try:
        check_range(f"real part of {where}.{name}", [p.real for p in poles], high=0.0)
    except ValueError as exc:
        raise ValueError(f"{exc} (the poles themselves, negative for a stable loop; a study "
                         "file's controller.position_pole and yaw_pole are their speeds, "
                         "positive)") from None  # fmt: skip
    return poles_to_gains(np.asarray(poles))


def _lambda(ax, poles, lam, n) -> np.ndarray:
    if lam is not None:
        out = np.asarray(lam, np.float64)
        if out.shape != (n,):
            raise ValueError(f"lambda_{ax} must have {n} entries; got shape {out.shape}")
        return out
    p = np.asarray(poles)
    if p.shape != (n,):
        raise ValueError(f"{ax}_poles must have {n} entries; got shape {p.shape}")
    check_range(f"real part of {ax}_poles", np.real(p), high=0.0)
    return poles_to_gains(p)


def _flat(v) -> np.ndarray:
    if isinstance(v, dict):
        return np.concatenate([np.ravel(np.asarray(v[k], np.float64)) for k in sorted(v)])
    return np.ravel(np.asarray(v, np.float64))


def _close(a, b, rtol=1e-9) -> bool:
    try:
        x, y = _flat(a), _flat(b)
    except (TypeError, ValueError, KeyError):
        return False
    return x.shape == y.shape and bool(np.allclose(x, y, rtol=rtol, atol=0.0))


def tune_mask(
    gamma: bool = True,
    alpha: bool = True,
    filter_time_constant: bool = False,
    position_poles: bool = True,
    yaw_poles: bool = True,
) -> TunableGains:
    """A boolean pytree saying which gains are tuned (True) and which are frozen (for
    `eqx.partition`; it fits shared and per-axis `TunableGains` alike)."""
    mask = object.__new__(TunableGains)  # a filter spec: leaves are bools, no shapes to check
    spec = {"log_gamma": gamma, "log_gamma_yaw": gamma, "log_alpha": alpha,
            "log_alpha_yaw": alpha, "log_filter_time_constant": filter_time_constant,
            "log_position_routh": position_poles, "log_yaw_routh": yaw_poles}  # fmt: skip
    for name, value in spec.items():
        object.__setattr__(mask, name, bool(value))
    return mask


def save_gains(gains: TunableGains, path: str | Path) -> Path:
    """Write `gains` as JSON (loadable by `load_gains`, and by the CLI's `--gains`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(gains.to_dict(), indent=2))
    return path


def load_gains(path: str | Path) -> TunableGains:
    """Read gains written by `save_gains` (ValueError naming the file if it cannot be read,
    is not JSON, has an unknown or missing key or a value out of range)."""
    try:
        d = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise ValueError(f"cannot read the gains file {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ValueError(f"gains file {path} is not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"gains file {path} is not valid JSON: {exc}") from None
    return TunableGains.from_dict(d, where=f"gains file {path}")


def resolve_gains(gains) -> tuple[TunableGains | None, str | None]:
    """Gains given as None, a `TunableGains`, a dict (`TunableGains.to_dict`) or the path of
    a gains file (`save_gains`, `hosmjax tune`); returns them and where they came from (the
    path as given, or a description)."""
    if gains is None:
        return None, None
    if isinstance(gains, TunableGains):
        return gains, "TunableGains object"
    if isinstance(gains, dict):
        source = str(gains.get("source") or "dict")
        return TunableGains.from_dict(gains, where="gains dict"), source
    return load_gains(gains), str(gains)


def gains_record(gains, source: str | None = None) -> dict | None:
    """The plain record of `gains` (anything `resolve_gains` takes): `to_dict()` plus
    ``"source"``. It is a valid gains file itself."""
    g, src = resolve_gains(gains)
    if g is None:
        return None
    return {**g.to_dict(), "source": src if source is None else source}


def same_gains(a: dict, b: dict, rtol: float = 1e-12) -> bool:
    """Whether two gains records hold the same gains (to `rtol`: a record read back and
    re-exported may differ in the last bit through the log coordinates)."""
    la, lb = loop_gains(a), loop_gains(b)
    return all(np.allclose(la[k], lb[k], rtol=rtol, atol=0.0) for k in LOOP_GAINS_KEYS)


def describe_gains(d: dict) -> str:
    """One line naming the gains of a record: gamma, alpha, filter constant, the closed-loop
    poles."""
    g = TunableGains.from_dict({k: v for k, v in d.items() if k != "source"})
    r = g.to_dict()

    def vec(v):
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k}: {vec(x)}" for k, x in v.items()) + "}"
        if isinstance(v, list) and any(isinstance(x, list) for x in v):
            return "(" + ", ".join(f"{x:.4g}" if not isinstance(x, list)
                                   else f"{x[0]:.4g}{x[1]:+.4g}j" for x in v) + ")"  # fmt: skip
        return "(" + ", ".join(f"{x:.6g}" for x in np.ravel(np.asarray(v, np.float64))) + ")"

    return (
        f"gamma = {vec(r['gamma'])}, alpha = {vec(r['alpha'])}, filter time constant "
        f"{vec(r['filter_time_constant'])} s, position poles {vec(r['position_poles'])}, "
        f"yaw poles {vec(r['yaw_poles'])}"
    )


def loop_gains(record) -> dict[str, np.ndarray]:
    """The values a closed loop takes from a gains record (`LOOP_GAINS_KEYS`, in the per-axis
    layout of `LOOP_GAINS_SHAPES`; shared gains repeated over the axes)."""
    g = record if isinstance(record, TunableGains) else TunableGains.from_dict(
        {k: v for k, v in record.items() if k != "source"})  # fmt: skip
    return {
        "position_gains": np.asarray(g.position_gains),
        "yaw_gains": np.asarray(g.yaw_gains),
        "filter_time_constant": np.asarray(g.filter_time_constant),
        "lambda_position": np.asarray(jnp.broadcast_to(g.lambda_position, (3, 4))),
        "lambda_yaw": np.asarray(g.lambda_yaw),
    }


def loop_from_gains(loop: ClosedLoop, values: dict) -> ClosedLoop:
    """`loop` with the observer and controller gains of `loop_gains` values (arrays, traced
    or not, in the layout of `LOOP_GAINS_SHAPES`)."""
    v = {k: jnp.asarray(values[k], jnp.float64) for k in LOOP_GAINS_KEYS}
    controller = ControllerGains(position=v["lambda_position"], yaw=v["lambda_yaw"])
    _check_paper_controller(loop)
    if not isinstance(loop.observer, HOSMObserver):
        return eqx.tree_at(lambda lp: lp.controller.gains, loop, controller)
    observer = HOSMObserver(
        lipschitz=loop.observer.lipschitz,
        filter_time_constant=v["filter_time_constant"],
        discretization=loop.observer.discretization,
        position_gains=v["position_gains"],
        yaw_gains=v["yaw_gains"],
    )
    return eqx.tree_at(lambda lp: (lp.controller.gains, lp.observer), loop,
                       (controller, observer))  # fmt: skip


def _check_paper_controller(loop) -> None:
    if not isinstance(loop.controller, FeedbackLinearization):
        raise TypeError(
            "gains records set the gains of the paper's controller (FeedbackLinearization); "
            f"the loop's controller is a {type(loop.controller).__name__}: tune it with a "
            "reparameterisation of its own (an object with apply(loop, smoothing, "
            "smoothing_mode))"
        )

