"""Whether a registered model may be served online: the one rule of ``drivecast serve`` and
``drivecast models promote``.

It lives here, below both, so that the server (serving/predictor.py) and the registry's verb
(training/cli.py, which may not import serving) refuse the same versions for the same reasons.
A model is servable when its checkpoint describes a prediction model (input features), carries
its recipe's full definition and that definition gives the recorded recipe id, the recipe's
input smoothing reads no frame after the last observed one (a causal recipe: not ``paper``'s
centred average), and it reads only inputs a server gives (``x``, ``emb``, ``img``).
"""

from __future__ import annotations

from typing import Any

from feature_store.recipes import Recipe
from training import predictor as trained


class NotServable(ValueError):
    """A registered model the server refuses to serve; the message says why."""


def recipe_of(meta: dict[str, Any], label: str) -> Recipe:
    """The exact recipe a model was trained on, from its checkpoint's definition;
    ``NotServable`` when the checkpoint has none or it does not give the model's recipe id."""
    definition = meta.get("recipe_definition")
    if definition is None:
        raise NotServable(
            f"{label}'s checkpoint carries no recipe definition (an older drivecast trained "
            "it): retrain it with drivecast train"
        )
    recipe = Recipe.from_definition(definition)
    if recipe.recipe_id != meta.get("recipe_id"):
        raise NotServable(
            f"{label}'s recipe definition gives id {recipe.recipe_id}, not its recorded "
            f"{meta.get('recipe_id')!r}: the checkpoint does not describe its own recipe"
        )
    return recipe


def servable_recipe(core: trained.Predictor, label: str) -> Recipe:
    """The recipe of the loaded model ``core`` (``training.predictor.load``) when it may be
    served online; ``NotServable`` saying why not (module docstring)."""
    meta = core.meta
    if "feature_names" not in meta:
        raise NotServable(f"{label} is not a prediction model (no input features)")
    recipe = recipe_of(meta, label)
    if not recipe.causal:
        s = recipe.smoothing
        raise NotServable(
            f"{label} cannot be served online: its recipe {recipe.name!r} smooths the inputs "
            f"with a {s.kind} {s.window}-point average, which reads {s.following} frames after "
            "the last observed one, frames the model must predict (future information leaks "
            "into its inputs). Serve a model of a causal recipe, e.g. 'corrected'."
        )
    ins = core.inputs
    unknown = sorted(set(ins) - {"x", "emb", "img"})
    if unknown or (core.kind == "torch" and "x" not in ins and "img" not in ins):
        raise NotServable(f"{label} reads inputs this server cannot give it: {list(ins)}")
    return recipe
