"""Tree and linear baselines on the flattened observed window: XGBoost, LightGBM, stacked.

Every baseline reads the same ``x`` (B, T, F) as the recurrent models (already normalised),
flattens it to (B, T*F) (frame-major: frame 0's F features, then frame 1's, ...) and predicts
the P*K accelerations, returned as (B, P, K) in m/s^2. One interface:
``fit(x, y, x_val=None, y_val=None)``, ``predict(x)``, ``save(path)`` / ``TreeBaseline.load``.

- ``xgboost``: one ``XGBRegressor`` with a native multi-output target (one tree per output per
  round); early stopping on the validation split when one is given.
- ``lightgbm``: one ``LGBMRegressor`` per output (LightGBM has no multi-output objective),
  each early-stopped on its validation column.
- ``stacked``: a Ridge and an ExtraTrees regressor under a linear (RidgeCV) meta-learner per
  output fitted on their out-of-fold predictions (``Stack``); the paper's "stacked linear
  regressor". It does its own cross-validation, so ``x_val`` is not used for fitting; its
  trees, features per split and folds are chosen on validation by the trainer
  (training/trainers.py ``SETTINGS``).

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
        # Learning rate 0.1: on the 204-segment world's validation, MAE x 0.1863 against 0.05's
        # 0.1860 in 56 % of the time (early stopping halves the trees).
        {"n_estimators": 1000, "learning_rate": 0.1, "num_leaves": 31, "subsample": 0.8,
         "subsample_freq": 1, "colsample_bytree": 0.8},
        {"n_estimators": 40, "learning_rate": 0.3, "num_leaves": 15},
    ),
    "stacked": (
        {"ridge_alpha": 1.0, "n_estimators": 100, "min_samples_leaf": 5, "max_features": 0.3,
         "cv": 3},
        {"n_estimators": 20},
    ),
}  # fmt: skip


class TreeBaseline:
    """A tree/linear baseline on flattened windows; see the module docstring for the names.

    ``params`` override the defaults (estimator parameter names for xgboost and lightgbm;
    ``ridge_alpha``, ``n_estimators``, ``min_samples_leaf``, ``max_features``, ``cv`` for
    stacked). ``arch`` records everything needed to rebuild the unfitted estimator.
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
        if self.name == "xgboost" or isinstance(self.models[0], Stack):
            out = self.models[0].predict(x2).reshape(len(x2), -1)  # (B, P*K)
        else:  # one estimator per output (lightgbm; stacked models of before Stack)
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
        p = self.params
        stack = Stack(p["ridge_alpha"], p["n_estimators"], p["min_samples_leaf"],
                      p["max_features"], p["cv"], self.seed, self.n_jobs)  # fmt: skip
        self.models = [stack.fit(x, y)]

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


class Stack:
    """The paper's stacked linear regressor over every output at once: a Ridge and an
    ExtraTrees forest (both multi-output: one fit serves all P*K outputs) and, per output, a
    linear meta-learner (RidgeCV) on their out-of-fold predictions of that output.

    scikit-learn's ``StackingRegressor`` is single-output, so the paper's recipe through it
    fitted ``cv + 1`` forests per output: 10 outputs x 6 forests x 300 trees took 1,119 s on
    3,885 windows (one thread). The folds are ``KFold(cv)`` without shuffling, as the
    ``StackingRegressor`` default: consecutive windows, so a fold holds whole stretches of
    segments rather than neighbours of the windows it predicts.
    """

    def __init__(self, ridge_alpha: float, n_estimators: int, min_samples_leaf: int,
                 max_features: float, cv: int, seed: int, n_jobs: int) -> None:  # fmt: skip
        from sklearn.ensemble import ExtraTreesRegressor
        from sklearn.linear_model import Ridge

        self.cv = cv
        self.ridge = Ridge(alpha=ridge_alpha)
        self.trees = ExtraTreesRegressor(
            n_estimators=n_estimators, min_samples_leaf=min_samples_leaf,
            max_features=max_features, random_state=seed, n_jobs=n_jobs,
        )  # fmt: skip
        self.meta: list[Any] = []

    def fit(self, x: np.ndarray, y: np.ndarray) -> Stack:
        from sklearn.linear_model import RidgeCV
        from sklearn.model_selection import KFold, cross_val_predict

        folds = KFold(self.cv)
        oof = [cross_val_predict(m, x, y, cv=folds) for m in (self.ridge, self.trees)]
        self.ridge.fit(x, y)
        self.trees.fit(x, y)
        self.meta = [RidgeCV().fit(np.column_stack([o[:, j] for o in oof]), y[:, j])
                     for j in range(y.shape[1])]  # fmt: skip
        return self

    def predict(self, x: np.ndarray) -> np.ndarray:
        """(B, T*F) → (B, P*K)."""
        base = [self.ridge.predict(x), self.trees.predict(x)]
        return np.column_stack([m.predict(np.column_stack([b[:, j] for b in base]))
                                for j, m in enumerate(self.meta)])  # fmt: skip


def _flat(a: np.ndarray, name: str) -> np.ndarray:
    """(B, T, F) → (B, T*F), frame-major."""
    a = np.asarray(a)
    if a.ndim != 3:
        raise ValueError(f"{name} must be (B, T, F) or (B, P, K), got shape {a.shape}")
    return a.reshape(len(a), -1)
