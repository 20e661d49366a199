"""Tree and linear baselines on the flattened observed window: XGBoost, LightGBM, stacked.

Every baseline reads the same ``x`` (B, T, F) as the recurrent models (already normalised),
flattens it to (B, T*F) (frame-major: frame 0's F features, then frame 1's, ...) and predicts
the P*K accelerations, returned as (B, P, K) in m/s^2. One interface:
``fit(x, y, x_val=None, y_val=None)``, ``predict(x)``, ``save(path)`` / ``TreeBaseline.load``.

- ``xgboost``: one ``XGBRegressor`` with a native multi-output target (one tree per output per
  round); early stopping on the validation split when one is given.
- ``lightgbm``: one ``LGBMRegressor`` per output (LightGBM has no multi-output objective),
  each early-stopped on its validation column.
- ``stacked``: per output, a ``StackingRegressor`` of a Ridge and an ExtraTrees regressor under
  a linear (RidgeCV) meta-learner fitted on their out-of-fold predictions; the paper's
  "stacked linear regressor". It does its own cross-validation, so ``x_val`` is not used.

``quick=True`` shrinks every ensemble for smoke runs and tests. ``loss`` is what the trees fit
and early-stop on: ``mse`` (the paper's), ``l1`` (the report's MAE) or ``huber`` (delta one
training standard deviation of the output); ``stacked`` (Ridge) fits ``mse`` only.
"""

from __future__ import annotations

import io
import os
from typing import Any

import joblib
import numpy as np

NAMES = ("xgboost", "lightgbm", "stacked")
_FORMAT = "drivecast-tree-baseline"
_EARLY_STOPPING_ROUNDS = 30
LOSSES = ("mse", "l1", "huber")
STACKED_LOSSES = ("mse",)
_LGB_OBJECTIVE = {"mse": "l2", "l1": "l1", "huber": "huber"}
_XGB_OBJECTIVE = {"mse": "reg:squarederror", "l1": "reg:absoluteerror",
                  "huber": "reg:pseudohubererror"}  # fmt: skip

# name -> (full defaults, quick overrides); keys are the estimator's own parameter names,
# except "stacked", whose keys are documented in _stacked.
_DEFAULTS: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    "xgboost": (
        {"n_estimators": 1000, "max_depth": 6, "learning_rate": 0.05, "subsample": 0.8,
         "colsample_bytree": 0.8, "tree_method": "hist"},
        {"n_estimators": 40, "max_depth": 3, "learning_rate": 0.3},
    ),
    "lightgbm": (
        {"n_estimators": 1000, "learning_rate": 0.05, "num_leaves": 31, "subsample": 0.8,
         "subsample_freq": 1, "colsample_bytree": 0.8},
        {"n_estimators": 40, "learning_rate": 0.3, "num_leaves": 15},
    ),
    "stacked": (
        {"ridge_alpha": 1.0, "n_estimators": 300, "min_samples_leaf": 5, "cv": 5},
        {"n_estimators": 20, "cv": 3},
    ),
}  # fmt: skip


class TreeBaseline:
    """A tree/linear baseline on flattened windows; see the module docstring for the names.

    ``params`` override the defaults (estimator parameter names for xgboost and lightgbm;
    ``ridge_alpha``, ``n_estimators``, ``min_samples_leaf``, ``cv`` for stacked). ``arch``
    records everything needed to rebuild the unfitted estimator.
    """

    def __init__(
        self,
        name: str,
        quick: bool = False,
        seed: int = 0,
        n_jobs: int = 2,
        loss: str = "mse",
        **params: Any,
    ) -> None:
        if name not in NAMES:
            raise ValueError(f"unknown baseline {name!r}; one of {list(NAMES)}")
        if loss not in (STACKED_LOSSES if name == "stacked" else LOSSES):
            ok = STACKED_LOSSES if name == "stacked" else LOSSES
            raise ValueError(f"{name} cannot fit loss {loss!r}; one of {', '.join(ok)}")
        full, quick_overrides = _DEFAULTS[name]
        if name == "stacked" and set(params) - set(full):
            raise ValueError(f"unknown stacked parameters {sorted(set(params) - set(full))}")
        self.name, self.seed, self.n_jobs, self.loss = name, seed, n_jobs, loss
        self.params = full | (quick_overrides if quick else {}) | params
        self.arch = {"name": name, "quick": quick, "seed": seed, "n_jobs": n_jobs, "loss": loss}
        self.arch |= params
        self.models: list[Any] = []  # one estimator (xgboost) or one per output
        self.shape: dict[str, int] = {}  # n_obs, n_features, n_pred, n_targets once fitted

    def fit(
        self,
        x: np.ndarray,
        y: np.ndarray,
        x_val: np.ndarray | None = None,
        y_val: np.ndarray | None = None,
    ) -> TreeBaseline:
        """Fit on ``x`` (B, T, F) and ``y`` (B, P, K); ``x_val``/``y_val`` for early stopping."""
        x2, y2 = _flat(x, "x"), _flat(y, "y")
        if len(x2) != len(y2):
            raise ValueError(f"x has {len(x2)} windows, y {len(y2)}")
        self.shape = {"n_obs": x.shape[1], "n_features": x.shape[2],
                      "n_pred": y.shape[1], "n_targets": y.shape[2]}  # fmt: skip
        val = None
        if (x_val is None) != (y_val is None):
            raise ValueError("give both x_val and y_val, or neither")
        if x_val is not None and self.name != "stacked":
            val = (self._flat_x(x_val), _flat(y_val, "y_val"))
        fit = {"xgboost": self._fit_xgboost, "lightgbm": self._fit_lightgbm,
               "stacked": self._fit_stacked}[self.name]  # fmt: skip
        fit(x2, y2, val)
        return self

    def predict(self, x: np.ndarray) -> np.ndarray:
        """``x`` (B, T, F) → (B, P, K) float32 accelerations."""
        if not self.models:
            raise RuntimeError(f"{self.name} baseline is not fitted")
        x2 = self._flat_x(x)
        if self.name == "xgboost":
            out = self.models[0].predict(x2).reshape(len(x2), -1)  # (B, P*K)
        else:
            out = np.stack([m.predict(x2) for m in self.models], axis=1)  # (B, P*K)
        return out.astype(np.float32).reshape(len(x2), self.shape["n_pred"], -1)

    def _flat_x(self, x: np.ndarray) -> np.ndarray:
        x2 = _flat(x, "x")
        if self.shape and x.shape[1:] != (self.shape["n_obs"], self.shape["n_features"]):
            want = (self.shape["n_obs"], self.shape["n_features"])
            raise ValueError(f"x must be (B, {want[0]}, {want[1]}), got {x.shape}")
        return x2

    def _fit_xgboost(self, x, y, val) -> None:
        import xgboost

        extra = {"huber_slope": float(y.std())} if self.loss == "huber" else {}
        model = xgboost.XGBRegressor(
            **self.params, **extra, objective=_XGB_OBJECTIVE[self.loss],
            random_state=self.seed, n_jobs=self.n_jobs,
            early_stopping_rounds=_EARLY_STOPPING_ROUNDS if val else None,
        )  # fmt: skip
        model.fit(x, y, eval_set=[val] if val else None, verbose=False)
        self.models = [model]

    def _fit_lightgbm(self, x, y, val) -> None:
        import lightgbm

        self.models = []
        for j in range(y.shape[1]):
            # Contiguous columns: LightGBM copies (and warns about) strided slices.
            target = np.ascontiguousarray(y[:, j])
            extra = {"alpha": float(target.std()) or 1.0} if self.loss == "huber" else {}
            model = lightgbm.LGBMRegressor(
                **self.params, **extra, objective=_LGB_OBJECTIVE[self.loss],
                random_state=self.seed, n_jobs=self.n_jobs, verbose=-1,
            )  # fmt: skip
            if val:
                stop = lightgbm.early_stopping(_EARLY_STOPPING_ROUNDS, verbose=False)
                val_y = np.ascontiguousarray(val[1][:, j])
                model.fit(x, target, eval_X=(val[0],), eval_y=(val_y,), callbacks=[stop])
            else:
                model.fit(x, target)
            self.models.append(model)

    def _fit_stacked(self, x, y, val) -> None:
        from sklearn.ensemble import ExtraTreesRegressor, StackingRegressor
        from sklearn.linear_model import Ridge, RidgeCV

        p = self.params
        self.models = []
        for j in range(y.shape[1]):
            trees = ExtraTreesRegressor(
                n_estimators=p["n_estimators"], min_samples_leaf=p["min_samples_leaf"],
                random_state=self.seed, n_jobs=self.n_jobs,
            )  # fmt: skip
            model = StackingRegressor(
                [("ridge", Ridge(alpha=p["ridge_alpha"])), ("trees", trees)],
                final_estimator=RidgeCV(), cv=p["cv"],
            )  # fmt: skip
            self.models.append(model.fit(x, y[:, j]))

    def to_bytes(self) -> bytes:
        """The fitted estimators and shapes, serialised with joblib (what ``save`` writes)."""
        buf = io.BytesIO()
        state = {"format": _FORMAT, "arch": self.arch, "shape": self.shape, "models": self.models}
        joblib.dump(state, buf)
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> TreeBaseline:
        """Inverse of ``to_bytes``. Unpickles: only load files you trust."""
        state = joblib.load(io.BytesIO(data))
        if not isinstance(state, dict) or state.get("format") != _FORMAT:
            raise ValueError("not a drivecast tree-baseline file")
        arch = dict(state["arch"])
        model = cls(arch.pop("name"), **arch)
        model.shape, model.models = state["shape"], state["models"]
        return model

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the fitted baseline to ``path`` (a joblib file)."""
        with open(path, "wb") as f:
            f.write(self.to_bytes())

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> TreeBaseline:
        """Read a baseline written by ``save``."""
        with open(path, "rb") as f:
            return cls.from_bytes(f.read())


def _flat(a: np.ndarray, name: str) -> np.ndarray:
    """(B, T, F) → (B, T*F), frame-major."""
    a = np.asarray(a)
    if a.ndim != 3:
        raise ValueError(f"{name} must be (B, T, F) or (B, P, K), got shape {a.shape}")
    return a.reshape(len(a), -1)
