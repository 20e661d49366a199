"""What identifies an embedding: its spec and model id, computable without importing torch.

The ETL decides what is left to embed (and so whether it has anything to do at all) before it
pays for importing torch; everything here is plain Python for that reason. models.py builds the
backbones and checks that torchvision's weights agree with the names used here.
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass, replace
from importlib.metadata import version
from pathlib import Path

# Architecture -> width of the penultimate (pooled) features.
FEATURE_DIMS: dict[str, int] = {"resnet18": 512, "resnet50": 2048, "resnet152": 2048}
# The one default embedding model of every job (ETL, trainer, server). resnet50: ImageNet
# features close to the paper's ResNet152V2 at a third of its CPU cost per image.
DEFAULT_EMBEDDING_MODEL = "resnet50"
# Bump whenever decode.py changes the pixels a model sees (geometry, interpolation, decode
# reduction rule, normalisation): it is part of every model id, so old cache entries go stale.
PREPROCESS_VERSION = 1
_SAFE_ID = re.compile(r"^[A-Za-z0-9._-]+$")


# torchvision's recommended (DEFAULT) ImageNet weights of each model; models.py checks that the
# installed torchvision agrees, so an id never names weights other than the ones loaded.
IMAGENET_WEIGHTS: dict[str, str] = {
    "resnet18": "IMAGENET1K_V1",
    "resnet50": "IMAGENET1K_V2",
    "resnet152": "IMAGENET1K_V2",
}


class WeightsUnavailable(RuntimeError):
    """The requested weights cannot be loaded (e.g. ImageNet weights offline, no cache)."""


@dataclass(frozen=True)
class EmbeddingSpec:
    """What determines an embedding: architecture, weights, seed (random only), input size.

    ``model``: resnet18 | resnet50 | resnet152 (default ``DEFAULT_EMBEDDING_MODEL``).
    ``weights``: "imagenet" | "random" | a state-dict path. ``seed``: used by "random" only.
    ``image_size``: side of the square model input in pixels. ``native``: each image at its
    own size instead (the regions' crops: feature_store/regions.py), ``image_size`` unused.
    """

    model: str = DEFAULT_EMBEDDING_MODEL
    weights: str = "imagenet"
    seed: int = 0
    image_size: int = 224
    native: bool = False

    def __post_init__(self) -> None:
        if self.model not in FEATURE_DIMS:
            raise ValueError(f"unknown embedding model {self.model!r}; one of {list(FEATURE_DIMS)}")
        if not self.weights:
            raise ValueError("weights must be 'imagenet', 'random' or a state-dict path")
        # ResNets downsample 32x; below that the pooled map is empty.
        if not 32 <= self.image_size <= 2048:
            raise ValueError(f"image_size must be in [32, 2048] pixels, got {self.image_size}")

    @property
    def weights_kind(self) -> str:
        """ "imagenet", "random" or "path"."""
        return self.weights if self.weights in ("imagenet", "random") else "path"

    @property
    def dim(self) -> int:
        """Embedding width D."""
        return FEATURE_DIMS[self.model]


_FILE_HASHES: dict[tuple[str, int, int, int, int], str] = {}


def file_sha256(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file's bytes, memoised within the process per (path, inode, size, times).

    A rewritten file changes its ctime/mtime (or inode, if replaced), so the memo cannot serve a
    stale hash; it saves rehashing a 230 MB resnet152 file in every ``DoFn.setup``.
    """
    p = Path(path).resolve()
    st = p.stat()
    key = (str(p), st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
    if key not in _FILE_HASHES:
        h = hashlib.sha256()
        with p.open("rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
        _FILE_HASHES[key] = h.hexdigest()
    return _FILE_HASHES[key]


def weights_tag(spec: EmbeddingSpec) -> str:
    """The weights part of the model id: imagenet variant, random + seed, or file hash."""
    if spec.weights_kind == "imagenet":
        return IMAGENET_WEIGHTS[spec.model].lower().replace("_", "-")  # imagenet1k-v2
    if spec.weights_kind == "random":
        # torchvision's init code decides the random values, so its version is part of them.
        tv = ".".join(version("torchvision").split("+")[0].split(".")[:2])
        return f"random-seed{spec.seed}-tv{tv}"
    path = Path(spec.weights)
    if not path.is_file():
        raise WeightsUnavailable(
            f"--weights {spec.weights!r} is neither 'imagenet', 'random' nor an existing file"
        )
    return f"file-sha256-{file_sha256(path)[:16]}"


def preprocess_tag(image_size: int, native: bool = False) -> str:
    """The preprocessing part of the model id (decode.py documents each step).

    Tokens: code version, input size, whole-frame stretch (no crop), INTER_AREA resize, reduced
    JPEG decode (largest of 1/8, 1/4, 1/2 keeping the size), RGB order, ImageNet mean/std.
    ``native``: the image at its own size, fully decoded (no resize), RGB, ImageNet mean/std.
    """
    if native:
        return f"pp{PREPROCESS_VERSION}-native-full-rgb-imnorm"
    return f"pp{PREPROCESS_VERSION}-{image_size}x{image_size}-stretch-area-jpegred-rgb-imnorm"


def model_id(spec: EmbeddingSpec) -> str:
    """A filesystem- and hive-partition-safe id that changes with anything changing the vectors.

    E.g. ``resnet50-avgpool_imagenet1k-v2_pp1-224x224-stretch-area-jpegred-rgb-imnorm``.
    """
    mid = f"{spec.model}-avgpool_{weights_tag(spec)}_{preprocess_tag(spec.image_size, spec.native)}"
    if not _SAFE_ID.match(mid):
        raise AssertionError(f"model id {mid!r} has unsafe characters")
    return mid


def model_id_of(model: str, weights: str, seed: int = 0, image_size: int = 224) -> str:
    """The model id of an embedding model given by its command-line settings."""
    return model_id(EmbeddingSpec(model, weights, seed, image_size))


# The regions' crops (feature_store/regions.py: 64x64 to 256x64 px) go through the run's model
# at their own size, not stretched to the whole image's 224 px square: every pixel of a crop is
# seen once, none invented, and ResNet18 on a 64 x 256 band costs a third of a 224 px image.
# ``native`` is in the crops' model id, so their vectors are never taken for the whole image's.
def region_spec(spec: EmbeddingSpec) -> EmbeddingSpec:
    """The spec the run's region crops are embedded with: ``spec``, each crop at its size."""
    return replace(spec, native=True)


def region_model_id_of(model: str, weights: str, seed: int = 0) -> str:
    """The model id of the region crops' vectors of the run's embedding settings."""
    return model_id(region_spec(EmbeddingSpec(model, weights, seed)))
