"""A registered model driving vehicles from their simulated states: state in, acceleration out,
for any number of vehicles in one batched forward (the replay's followers, a platoon's, and
whatever else moves vehicles: a traffic simulator's).

``Policy(predictor)`` wraps the server's own ``serving.predictor.Predictor``. Each vehicle
carries its recent history: ``policy.history`` frames (the recipe's 10 observed frames plus the
4 its trailing average reads before them), raw as the store holds them, oldest first. One
``policy.step(window, speed, dt)`` then

1. smooths every vehicle's window with the recipe's causal average (``serving.predictor.smooth``:
   the dataset builder's numbers) and keeps the last ``past`` frames,
2. runs one batched forward (``Predictor.forward``, what the server and evaluation run) of
   the first predicted step alone (``steps=1``: the same values as the full forward's first
   step; an LSTM then runs one decoder step instead of five),
3. takes that step's ``accel_long_mps2``,
4. clips it to ``ACCEL_BOUNDS_MPS2`` and brakes no harder than stops the car within ``dt``
   (speed never goes below 0): the result is the acceleration actually applied, with the
   speed it reaches. A non-finite prediction stays NaN there (the caller's failure).

``policy.step_tensor(window, speed, dt)`` is the same step on torch tensors, differentiable
(closed-loop fine-tuning backpropagates through it, simulation/finetune.py): the smoothing as
``serving.predictor.smoothing_weights`` (the same smoothing's code, as a matrix), training's
``Predictor.differentiable`` (the same normalisers, model and persistence), and the same
``applied`` rule (4.), which takes numpy arrays and torch tensors alike.

``policy.window(columns)`` builds the raw ``(N, L, F)`` window in the model's input order from
per-vehicle column histories, each input not given taken from ``fill``; ``STRAIGHT_ROAD`` is
the fill for a car on a straight single-lane road behind one front car (docs/simulation.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the server's code loads torch: imported where a policy is made or steps
    from serving.predictor import Predictor

SPEED, ACCEL, GAP, REL_SPEED = (
    "speed_long_mps", "accel_long_mps2", "front_gap_m", "front_rel_speed_long_mps",
)  # fmt: skip
LEAD_ACCEL = "front_accel_long_mps2"
TARGET = "accel_long_mps2"
# Braking near a dry road's grip (about 0.9 g) and a strong car's full throttle.
ACCEL_BOUNDS_MPS2 = (-9.0, 5.0)
# A traffic count for a road with a few cars in view: the median of num_v_labels over the
# car-following frames (a front car under 60 m) of the synthetic stores measured (10).
STRAIGHT_ROAD_LABELS = 10.0
# The inputs a car on a straight, flat single-lane road behind one front car has, besides its
# own longitudinal motion and its front car's (speed, acceleration, gap, closing speed).
STRAIGHT_ROAD: dict[str, float] = {
    "speed_lat_mps": 0.0,
    "accel_lat_mps2": 0.0,
    "yaw_rate_rps": 0.0,
    "path_curvature_per_m": 0.0,
    "front_found": 1.0,
    "front_dy_m": 0.0,
    "front_rel_speed_lat_mps": 0.0,
    "num_v_labels": STRAIGHT_ROAD_LABELS,
}


@dataclass(frozen=True)
class Action:
    """One step's outcome per vehicle, ``(N,)`` each: ``accel_mps2`` applied (clipped, and no
    harder than stops the car; NaN where the model returned a non-finite value),
    ``speed_mps`` after dt (NaN there too), and ``inputs`` ``(N, past, F)``, the smoothed
    window the model read."""

    accel_mps2: np.ndarray
    speed_mps: np.ndarray
    inputs: np.ndarray

    @property
    def failed(self) -> np.ndarray:
        """``(N,)`` bool: the model returned a non-finite acceleration."""
        return ~np.isfinite(self.accel_mps2)


def applied(pred, speed_mps, dt_s, bounds: tuple[float, float] = ACCEL_BOUNDS_MPS2):
    """``(accel applied, speed after dt)`` of the predicted acceleration ``pred`` (m/s²) of
    vehicles at ``speed_mps`` over ``dt_s``: clipped to ``bounds``, and no harder than stops
    the car (speed never below 0), so the acceleration is the speed change actually made; NaN
    stays NaN. Numpy arrays or torch tensors alike (autograd follows the tensors)."""
    lo, hi = bounds
    v_new = (speed_mps + pred.clip(lo, hi) * dt_s).clip(min=0.0)
    return (v_new - speed_mps) / dt_s, v_new


class Policy:
    """A registered model (a serving ``Predictor``) as a longitudinal controller (module
    docstring). ValueError for a model that does not predict ``accel_long_mps2``."""

    def __init__(self, model: Predictor, bounds: tuple[float, float] = ACCEL_BOUNDS_MPS2):
        if TARGET not in model.targets:
            raise ValueError(
                f"{model.name}:{model.version} predicts {list(model.targets)}, not {TARGET}: "
                "a simulation drives the car with its longitudinal acceleration"
            )
        self.model = model
        self.bounds = bounds
        self._target = list(model.targets).index(TARGET)
        self._weights = None  # step_tensor's smoothing matrix (torch), made on its first call

    @property
    def label(self) -> str:
        return f"{self.model.name}:{self.model.version}"

    @property
    def inputs(self) -> tuple[str, ...]:
        """The window's columns, in order (the model's inputs)."""
        return self.model.inputs

    @property
    def history(self) -> int:
        """Frames of history each vehicle needs (fewer, down to ``past``, read as a run's
        start, as the dataset builder reads one)."""
        return self.model.history

    def window(
        self, columns: Mapping[str, np.ndarray], fill: Mapping[str, float] = STRAIGHT_ROAD
    ) -> np.ndarray:
        """``(N, L, F)`` raw window in ``inputs`` order: each input from ``columns`` (name →
        ``(N, L)`` raw values, oldest first), else the constant ``fill[name]``; KeyError
        names the inputs neither gives."""
        missing = [c for c in self.inputs if c not in columns and c not in fill]
        if missing:
            raise KeyError(f"{self.label} reads {missing}: give their histories or a fill value")
        shape = np.shape(next(iter(columns.values())))
        out = np.empty((*shape, len(self.inputs)))
        for j, name in enumerate(self.inputs):
            out[..., j] = columns[name] if name in columns else fill[name]
        return out

    def step(self, window: np.ndarray, speed_mps: np.ndarray, dt_s: np.ndarray | float) -> Action:
        """Every vehicle's action (module docstring): ``window`` ``(N, L, F)`` raw in
        ``inputs`` order (``L`` at least ``past``; the last ``history`` frames are read),
        ``speed_mps`` ``(N,)`` its speed now, ``dt_s`` the step (s, scalar or ``(N,)``)."""
        from serving.predictor import smooth

        xs = smooth(window[:, -self.history :], self.model.recipe)  # (N, past, F) float32
        pred = self.model.forward(xs, steps=1)[:, 0, self._target].astype(np.float64)  # (N,)
        accel, v_new = applied(pred, np.asarray(speed_mps, np.float64), dt_s, self.bounds)
        return Action(accel, v_new, xs)

    def step_tensor(self, window, speed_mps, dt_s):
        """``step`` on torch tensors, differentiable (module docstring): ``window`` ``(N, L,
        F)`` float64 raw in ``inputs`` order, ``speed_mps`` ``(N,)`` float64, ``dt_s`` ``(N,)``
        → ``(accel applied, speed after dt)``, ``(N,)`` float64 tensors each. ValueError for a
        model without a differentiable forward (training/predictor.py says which)."""
        import torch

        from serving.predictor import smoothing_weights

        w = window[:, -self.history :]
        n = w.shape[1]
        if self._weights is None or self._weights.shape[1] != n:
            self._weights = torch.from_numpy(smoothing_weights(n, self.model.recipe))
        xs = (self._weights.to(w.dtype) @ w).float()  # (N, past, F), as smooth's float32
        pred = self.model.trained.differentiable(xs, steps=1)[:, 0, self._target].double()
        return applied(pred, speed_mps, dt_s, self.bounds)
