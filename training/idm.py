"""The Intelligent Driver Model (Treiber et al. 2000), fitted by bounded, robust least squares.

    a = a_max [1 - (v / v0)^delta - (s* / s)^2],  s* = s0 + v T + v dv / (2 sqrt(a_max b))

with v the car's longitudinal speed (m/s), s the gap to the front car (m), dv = v - v_lead the
closing speed (m/s, positive when approaching). Without a front car only the free-road term
``a_max [1 - (v / v0)^delta]`` applies. Gap and speed are whatever the recipe measures (the
paper's dx is centre to centre, so a fitted s0 absorbs the car lengths).

Prediction: the IDM is rolled forward P steps of ``dt`` from the last observed state, the lead
car keeping its last speed; speed never goes below 0 (a stopped car does not reverse), so the
reported acceleration is the speed change actually applied. Lateral (and vertical) = 0.

Fitting: bounded ``scipy.optimize.least_squares`` of the predicted minus the true longitudinal
acceleration ``y[..., 0]`` (a_{t+1} = (v_{t+1} - v_t) / dt drives the car from frame t to
t+1), in one of the named ``FITS``, each a ``Fit`` of three choices:

- ``loss``: ``linear`` (plain least squares) or ``soft_l1`` (robust: quadratic below
  ``f_scale`` m/s^2, linear above), so that the large errors of what the IDM cannot see (a
  red light, a queue beyond the labels, a lead's brake lights, the pedal's lag behind the
  command) do not dominate the fit;
- ``windows``: ``all`` the training windows, or only ``front`` those with a front car at the
  last observed frame (the ones the interaction term explains);
- ``horizon``: ``first`` future step only, or ``rollout``: all P steps of the rollout
  ``predict`` makes, so the fit is judged as the IDM is used.

``delta`` is fixed (4, the usual value) unless ``fit_delta``: it is poorly identified from
car-following data. The trainer (training/trainers.py, ``IDMTrainer``) fits every one of
``FITS`` on the training split and keeps the one with the lowest validation MAE, as the learned
models choose their form (training/forms.py); the first, ``linear/all/first`` (the textbook
fit), wins ties and is the one fitted when there is no validation split. ``report`` records
the chosen fit, its parameters and which sit at a bound; the trainer adds every candidate's
validation MAE and parameters, and the IDM's and zero's validation MAE over all windows and
over those with a front car (``val_mae_front``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares

PARAM_NAMES = ("a_max", "v0", "time_headway", "s0", "b", "delta")
# Physically plausible ranges: (lower, upper) per parameter, units as in IDMParams; every fit
# of the IDM (this one, the closed-loop calibration of simulation/calibrate.py) keeps to them.
BOUNDS = {"a_max": (0.05, 10.0), "v0": (0.5, 70.0), "time_headway": (0.05, 10.0),
           "s0": (0.0, 20.0), "b": (0.05, 15.0), "delta": (1.0, 10.0)}  # fmt: skip
_START = {"a_max": 1.0, "v0": 20.0, "time_headway": 1.5, "s0": 2.0, "b": 2.0, "delta": 4.0}
LOSSES = ("linear", "soft_l1")
WINDOWS = ("all", "front")
HORIZONS = ("first", "rollout")
F_SCALE_MPS2 = 0.5  # where soft_l1 turns from quadratic to linear (m/s^2)


@dataclass(frozen=True)
class Fit:
    """How the IDM is fitted: ``loss`` (``LOSSES``), ``windows`` (``WINDOWS``), ``horizon``
    (``HORIZONS``); see the module docstring."""

    loss: str = "linear"
    windows: str = "all"
    horizon: str = "first"

    def __post_init__(self) -> None:
        for value, known in ((self.loss, LOSSES), (self.windows, WINDOWS),
                             (self.horizon, HORIZONS)):  # fmt: skip
            if value not in known:
                raise ValueError(f"unknown IDM fit {value!r}; one of {', '.join(known)}")

    @property
    def label(self) -> str:
        return f"{self.loss}/{self.windows}/{self.horizon}"


# The candidates the trainer chooses among on validation; the textbook fit first (wins ties).
FITS = tuple(Fit(loss, w, h) for loss in LOSSES for w in WINDOWS for h in HORIZONS)


@dataclass(frozen=True)
class IDMParams:
    """a_max (m/s^2) maximum acceleration, v0 (m/s) desired speed, time_headway (s) T,
    s0 (m) jam gap, b (m/s^2) comfortable deceleration, delta (-) acceleration exponent."""

    a_max: float
    v0: float
    time_headway: float
    s0: float
    b: float
    delta: float = 4.0


def at_bounds(p: IDMParams, names: tuple[str, ...] = PARAM_NAMES[:-1]) -> list[str]:
    """The parameters among ``names`` that sit at (or within rounding of) a bound of
    ``BOUNDS``: a fit that ends there says the data pushed it out of the plausible range."""
    values = asdict(p)
    return [n for n in names if any(np.isclose(values[n], b) for b in BOUNDS[n])]


def idm_acceleration(
    p: IDMParams,
    speed: np.ndarray,
    gap: np.ndarray,
    closing: np.ndarray,
    front_found: np.ndarray,
    min_gap_m: float = 0.5,
) -> np.ndarray:
    """IDM acceleration (m/s^2), elementwise over arrays of one shape (speed m/s, gap m,
    closing m/s, front_found bool). Gaps below ``min_gap_m`` count as ``min_gap_m``: the
    interaction term then demands a hard brake instead of dividing by ~0."""
    v = np.maximum(speed, 0.0)
    free = 1.0 - (v / p.v0) ** p.delta
    s_star = p.s0 + v * p.time_headway + v * closing / (2.0 * np.sqrt(p.a_max * p.b))
    # s* < 0 (fast-opening gap) would make the term act like a pull; IDM clamps it at 0.
    interaction = (np.maximum(s_star, 0.0) / np.maximum(gap, min_gap_m)) ** 2
    return p.a_max * (free - np.where(front_found, interaction, 0.0))


class IDM:
    """IDM fitted to windows; ``fit`` / ``predict`` on explicit per-frame arrays.

    Arrays (B windows, T observed frames): ``speed`` (B, T) m/s longitudinal, ``gap`` (B, T) m,
    ``closing`` (B, T) m/s, ``front_found`` (B, T) bool; ``y`` (B, P, K) m/s^2 with the
    longitudinal acceleration at ``[..., 0]`` (the corrected recipe's vehicle-frame ax).
    ``dt`` (s) is the frame interval (Waymo: 0.1 s).
    """

    def __init__(
        self,
        dt: float = 0.1,
        delta: float = 4.0,
        fit_delta: bool = False,
        min_gap_m: float = 0.5,
        loss: str = "linear",
        windows: str = "all",
        horizon: str = "first",
        f_scale: float = F_SCALE_MPS2,
    ) -> None:
        self.dt, self.delta, self.fit_delta, self.min_gap_m = dt, delta, fit_delta, min_gap_m
        self.how, self.f_scale = Fit(loss, windows, horizon), f_scale
        self.arch = {"name": "idm", "dt": dt, "delta": delta, "fit_delta": fit_delta,
                     "min_gap_m": min_gap_m, "loss": loss, "windows": windows,
                     "horizon": horizon, "f_scale": f_scale}  # fmt: skip
        self.params: IDMParams | None = None
        self.shape: dict[str, int] = {}  # n_pred, n_targets once fitted
        self.report: dict[str, Any] = {}

    def _free(self) -> tuple[str, ...]:
        return PARAM_NAMES if self.fit_delta else PARAM_NAMES[:-1]

    def _params(self, theta: np.ndarray) -> IDMParams:
        values = dict(zip(self._free(), theta.tolist(), strict=True))
        return IDMParams(**({"delta": self.delta} | values))

    @classmethod
    def for_fit(cls, how: Fit, **kw: Any) -> IDM:
        """An unfitted IDM that ``fit`` fits as ``how`` says."""
        return cls(loss=how.loss, windows=how.windows, horizon=how.horizon, **kw)

    def fit(self, speed, gap, closing, front_found, y: np.ndarray) -> IDM:
        """Bounded least-squares fit of the IDM parameters as ``self.how`` says (module
        docstring); sets ``params`` and ``report``. ValueError when a ``front`` fit has no
        window with a front car."""
        v, s, dv, found = (a[:, -1] for a in _check(speed, gap, closing, front_found))
        y = np.asarray(y, np.float64)
        if y.ndim != 3 or len(y) != len(v):
            raise ValueError(f"y must be (B={len(v)}, P, K), got {y.shape}")
        how = self.how
        use = found if how.windows == "front" else np.ones(len(v), bool)
        if not use.any():
            raise ValueError("no training window has a front car: the IDM cannot fit on them")
        steps = y.shape[1] if how.horizon == "rollout" else 1
        target = y[use, :steps, 0]  # (B', steps) longitudinal accelerations, m/s^2
        state = (v[use], s[use], dv[use], found[use])

        def residuals(theta: np.ndarray) -> np.ndarray:  # (B' * steps,)
            return (self._rollout(self._params(theta), *state, steps) - target).ravel()

        names = self._free()
        lower, upper = (np.array([BOUNDS[n][i] for n in names]) for i in (0, 1))
        start = np.array([self.delta if n == "delta" else _START[n] for n in names])
        sol = least_squares(residuals, np.clip(start, lower, upper), bounds=(lower, upper),
                            x_scale="jac", loss=how.loss, f_scale=self.f_scale)  # fmt: skip
        self.params = self._params(sol.x)
        self.shape = {"n_pred": y.shape[1], "n_targets": y.shape[2]}
        self.report = {
            "fit": how.label,
            "loss": how.loss,
            "windows": how.windows,
            "horizon": how.horizon,
            "f_scale_mps2": self.f_scale if how.loss != "linear" else None,
            "params": asdict(self.params),
            # the fit's own residuals (its windows and steps), whatever the loss weighted
            "rmse_mps2": float(np.sqrt(np.mean(sol.fun**2))),
            "mae_mps2": float(np.mean(np.abs(sol.fun))),
            "n_windows": int(len(v)),
            "n_fit_windows": int(use.sum()),
            "n_free_road": int((~found).sum()),
            "n_gap_below_min": int((found & (s < self.min_gap_m)).sum()),
            "at_bound": at_bounds(self.params, names),
            "success": bool(sol.success),
            "message": str(sol.message),
        }  # fmt: skip
        return self

    def predict(self, speed, gap, closing, front_found) -> np.ndarray:
        """Roll the IDM P steps from the last observed state → (B, P, K) float32, m/s^2."""
        if self.params is None:
            raise RuntimeError("IDM is not fitted")
        v, s, dv, found = (a[:, -1] for a in _check(speed, gap, closing, front_found))
        out = np.zeros((len(v), self.shape["n_pred"], self.shape["n_targets"]), np.float32)
        out[..., 0] = self._rollout(self.params, v, s, dv, found, self.shape["n_pred"])
        return out

    def _rollout(self, p: IDMParams, v, s, dv, found, steps: int) -> np.ndarray:
        """(B, steps) float64 accelerations (m/s^2) of ``steps`` steps of ``dt`` from speed
        ``v``, gap ``s`` and closing speed ``dv`` (each (B,)), the lead keeping its speed."""
        v_lead = v - dv  # constant lead speed (m/s)
        out = np.zeros((len(v), steps))
        for step in range(steps):
            a = idm_acceleration(p, v, s, v - v_lead, found, self.min_gap_m)
            v_next = np.maximum(v + a * self.dt, 0.0)
            out[:, step] = (v_next - v) / self.dt
            # Constant acceleration over the step: the car covers dt (v + v_next) / 2.
            s = s - self.dt * ((v + v_next) / 2.0 - v_lead)
            v = v_next
        return out

    def state_dict(self) -> dict[str, Any]:
        """Fitted parameters, shapes and report as plain JSON-able values."""
        if self.params is None:
            raise RuntimeError("IDM is not fitted")
        return {"params": asdict(self.params), "shape": self.shape, "report": self.report}

    @classmethod
    def from_state_dict(cls, arch: dict[str, Any], state: dict[str, Any]) -> IDM:
        """Rebuild from ``arch`` (``IDM.arch``) and ``state_dict()``."""
        model = cls(**{k: v for k, v in arch.items() if k != "name"})
        model.params = IDMParams(**state["params"])
        model.shape, model.report = dict(state["shape"]), dict(state["report"])
        return model


def _check(speed, gap, closing, front_found) -> tuple[np.ndarray, ...]:
    arrays = [np.asarray(a, np.float64) for a in (speed, gap, closing)]
    found = np.asarray(front_found, bool)
    if found.ndim != 2 or any(a.shape != found.shape for a in arrays):
        shapes = [a.shape for a in (*arrays, found)]
        raise ValueError(f"speed, gap, closing, front_found must all be (B, T); got {shapes}")
    if not all(np.isfinite(a[found]).all() for a in arrays[1:]) or not np.isfinite(arrays[0]).all():
        raise ValueError("non-finite speed, or non-finite gap/closing where front_found")
    # Where no front car, gap and closing are 0 by convention; they are not read.
    return (*arrays, found)


# ------------------------------------------------------------------ recipes → IDM inputs
# Each recipe measures speed, gap and closing speed in its own columns and frame; the mapping
# is named per recipe, never guessed from which columns happen to be there.


def _corrected_inputs(col: dict[str, np.ndarray]) -> tuple[np.ndarray, ...]:
    # Vehicle frame: speed along the heading, the path gap, closing = -(front - own) speed.
    return (col["speed_long_mps"], col["front_gap_m"], -col["front_rel_speed_long_mps"],
            col["front_found"] > 0.5)  # fmt: skip


def _paper_inputs(col: dict[str, np.ndarray]) -> tuple[np.ndarray, ...]:
    # Global velocities; the relative velocity vf projected on the own velocity's direction;
    # dx (the paper's gap) is 0 when no front car was found (the paper's convention).
    speed = np.hypot(col["vx"], col["vy"])
    unit = np.stack([col["vx"], col["vy"]]) / np.maximum(speed, 1e-3)
    closing = -(col["vfx"] * unit[0] + col["vfy"] * unit[1])
    return speed, col["dx"], closing, col["dx"] != 0


IDM_INPUTS = {"corrected": _corrected_inputs, "paper": _paper_inputs}


def idm_inputs(recipe: str, feature_names: list[str], x_raw: np.ndarray) -> tuple[np.ndarray, ...]:
    """``(speed m/s, gap m, closing m/s, front_found bool)``, each (W, T), from a recipe's raw
    inputs ``x_raw`` (W, T, F) whose columns are ``feature_names``."""
    if recipe not in IDM_INPUTS:
        raise ValueError(f"the IDM has no input mapping for recipe {recipe!r}; "
                         f"known: {', '.join(IDM_INPUTS)}")  # fmt: skip
    col = {n: x_raw[..., i] for i, n in enumerate(feature_names)}
    return IDM_INPUTS[recipe](col)


def idm_predict(model: IDM, recipe: str, feature_names: list[str], x_raw: np.ndarray) -> np.ndarray:
    """IDM predictions (W, P, K) m/s^2 in the recipe's target frame: the corrected recipe's
    targets are longitudinal first; the paper's are global x, y (z), so the longitudinal
    acceleration is turned along the last observed velocity's direction."""
    out = model.predict(*idm_inputs(recipe, feature_names, x_raw))  # longitudinal at [..., 0]
    if recipe == "paper":
        v = x_raw[:, -1, [feature_names.index("vx"), feature_names.index("vy")]]  # (W, 2)
        unit = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-3)
        along = out[..., 0].copy()
        out[..., 0], out[..., 1] = along * unit[:, None, 0], along * unit[:, None, 1]
    return out
