"""The typed configuration of ``drivecast train``: a YAML file (``--config``) plus flags.

Loaded with ``drivecast.config.load_config`` like the ETL's: unknown keys are errors, every
value is checked here (``epochs`` >= 1, a known recipe, model and embedding model), and the
resolved config is written into every registered model's ``meta.json`` (``options``).

The embedding settings mean what they mean for ``drivecast etl``: ``embedding_model``,
``weights`` and ``seed`` name the embedding model (its ``model_id``) whose vectors the camera
models read. Left unset, the trainer uses the embedding model whose ETL vectors the store holds
for every image it needs (``DEFAULT_EMBEDDING_MODEL``'s first when several do); when the store
holds none, it runs ``DEFAULT_EMBEDDING_MODEL`` with ``imagenet`` weights (the ETL's defaults)
on the previews. ``train_seed`` seeds the models' initialisation, shuffling and ensembles.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import AliasChoices, Field, field_validator

from drivecast.config import StrictConfig
from feature_store.recipes import DEFAULT_RECIPE, RECIPES
from pipelines.embedding.ids import DEFAULT_EMBEDDING_MODEL, FEATURE_DIMS
from training.registry import RegistryRoot
from training.specs import MODELS

DEFAULT_WEIGHTS = "imagenet"  # the ETL's default (pipelines.config.ETLConfig)


def known_recipe(name: str) -> str:
    """``name`` if it is a shipped recipe (feature_store/recipes.py), else ValueError listing
    them: the check of every config that names a recipe (this one, the retraining cycle's)."""
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; one of {', '.join(RECIPES)}")
    return name


class TrainingConfig(StrictConfig):
    """Everything a training session uses; ``quick`` shrinks models and epochs (smoke runs)."""

    store: str = Field("data/store", description="feature store folder")
    models_dir: RegistryRoot = Field("data/models", description="model registry")
    datasets_dir: str | None = Field(None, description="default <store>/datasets")
    recipe: str = Field(DEFAULT_RECIPE, description="a recipe of feature_store/recipes.py")
    # The key of --model (one to one with the flags: tests/training/test_config_flags.py);
    # ``models``, its older name, still reads. A string is read as the flag's NAME,NAME.
    model: list[str] = Field(
        ["all"],
        validation_alias=AliasChoices("model", "models"),
        description="model names, or all",
    )
    quick: bool = Field(False, description="few epochs, small models: a smoke run")
    cell: Literal["lstm", "gru"] = "lstm"
    epochs: int | None = Field(None, ge=1, description="maximum epochs (default 150; quick 3)")
    train_seed: int = Field(0, description="seed of initialisation, shuffling, ensembles")
    embedding_model: str | None = Field(None, description="resnet18 | resnet50 | resnet152")
    weights: str | None = Field(None, description="imagenet | random | PATH to a state dict")
    seed: int | None = Field(None, description="seed of --weights random")
    image_size: int = Field(224, ge=32, le=2048, description="embedding model input side, px")
    embedding_cache: bool = Field(True, description="False: re-embed per batch (benchmark)")
    # Dropout on the camera models' embeddings (training only). 0.6 was chosen on the
    # validation split of a 36-segment world (docs/EXPERIMENTS.md): without it the camera
    # channels memorised the training segments and lost to lstm_12.
    cam_dropout: float = Field(0.6, ge=0.0, lt=1.0)
    # What learned models predict and the loss they fit (training/forms.py): "search" tries
    # each on validation and keeps the best; --target absolute --loss mse is the paper's form.
    target: Literal["search", "absolute", "residual"] = Field(
        "search", description="absolute | residual (over persistence) | search (on validation)"
    )
    loss: Literal["search", "mse", "l1", "huber"] = Field(
        "search", description="mse | l1 | huber | search (on validation)"
    )
    threads: int | None = Field(None, ge=1, description="torch CPU threads")
    # OpenMP threads busy-wait: on a shared 2-core machine one tree thread was 5-10x faster.
    tree_jobs: int = Field(1, ge=1, description="XGBoost / LightGBM / scikit-learn threads")
    max_batches: int | None = Field(None, ge=1, description="per epoch (benchmarks)")
    report_dir: str | None = Field(None, description="also write the report here")
    # MLflow experiment tracking (training/tracking.py); None: mlflow when MLFLOW_TRACKING_URI
    # is set, else none. It changes nothing that is trained.
    tracking: Literal["none", "mlflow"] | None = Field(None, description="none | mlflow")

    @field_validator("recipe")
    @classmethod
    def _known_recipe(cls, v: str) -> str:
        return known_recipe(v)

    @field_validator("model", mode="before")
    @classmethod
    def _comma_separated(cls, v: Any) -> Any:
        return [w.strip() for w in v.split(",") if w.strip()] if isinstance(v, str) else v

    @field_validator("model")
    @classmethod
    def _known_models(cls, v: list[str]) -> list[str]:
        bad = [n for n in v if n != "all" and n not in MODELS]
        if bad:
            raise ValueError(f"unknown model {bad[0]!r}; one of all, {', '.join(MODELS)}")
        if not v:
            raise ValueError("name at least one model (or all)")
        return v

    @field_validator("embedding_model")
    @classmethod
    def _known_embedding(cls, v: str | None) -> str | None:
        if v is not None and v not in FEATURE_DIMS:
            raise ValueError(f"unknown embedding model {v!r}; one of {', '.join(FEATURE_DIMS)}")
        return v

    @property
    def model_names(self) -> tuple[str, ...]:
        """The models to train, in the registry's order for ``all``."""
        return tuple(MODELS) if "all" in self.model else tuple(self.model)

    @property
    def embedding_given(self) -> bool:
        """Whether any embedding setting was given (else the store's ETL vectors are used)."""
        return any(v is not None for v in (self.embedding_model, self.weights, self.seed))

    def embedding_settings(self) -> tuple[str, str, int]:
        """``(model, weights, seed)`` of the embedding model the settings name (defaults filled)."""
        return (
            self.embedding_model or DEFAULT_EMBEDDING_MODEL,
            self.weights or DEFAULT_WEIGHTS,
            0 if self.seed is None else self.seed,
        )

    def fit_config(self):
        """The optimisation settings of one torch fit (training/train.py)."""
        from training.train import FitConfig

        kw: dict[str, Any] = {"seed": self.train_seed, "max_batches": self.max_batches}
        if self.epochs is not None:
            kw["epochs"] = self.epochs
        return FitConfig.quick(**kw) if self.quick else FitConfig(**kw)
