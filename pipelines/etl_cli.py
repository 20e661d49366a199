"""``drivecast etl``: run the Beam ETL from Waymo segment files into the feature store.

Arguments after ``--`` go to Beam's pipeline options,
e.g. ``-- --runner=DirectRunner --direct_running_mode=multi_processing --direct_num_workers=2``
or ``--runner=PortableRunner --job_endpoint=localhost:8099`` for Flink; an option no runner
recognises is refused.

Exit status: 0 when the store holds everything the inputs give; 1 when it is incomplete (a
segment the environment failed, e.g. a full disk, is pending: rerun the same command), when a
dask run lost its scheduler or every worker (one line; rerun), or, with ``--strict``, when this
run dead-lettered anything; 2 for a mistake in the command line (one line on stderr, never a
traceback).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import typing

from drivecast.config import load_config
from drivecast.errors import RunFailed, UsageError
from pipelines.config import ETLConfig

log = logging.getLogger("drivecast.etl")


def _default(key: str) -> str:
    """``(default: X)`` of ETLConfig's field ``key``: the help says what the config decides."""
    return f"(default: {ETLConfig.model_fields[key].default})"


def configure(parser: argparse.ArgumentParser) -> None:
    # extend: ``--input a --input b`` keeps both, as ``--input a b`` does (with nargs alone the
    # second flag silently replaced the first, and half of the input was never read)
    parser.add_argument("--input", nargs="+", action="extend", required=True,
                        help="tars, tfrecords, dirs, globs (repeatable)")  # fmt: skip
    parser.add_argument("--store", default=None, help=f"feature store folder {_default('store')}")
    parser.add_argument("--config", default=None, help="YAML file of ETL settings (flags win)")
    parser.add_argument("--cameras", choices=["FRONT", "all", "none"], default=None,
                        help=f"the cameras to embed {_default('cameras')}")  # fmt: skip
    parser.add_argument(
        "--embedding-model", choices=["resnet152", "resnet50", "resnet18"], default=None,
        help=f"the frozen ResNet of the embeddings {_default('embedding_model')}",
    )  # fmt: skip
    parser.add_argument(
        "--weights",
        default=None,
        help="imagenet (torchvision's pretrained), random (seeded, labelled) or a state-dict "
        f"PATH {_default('weights')}",
    )
    parser.add_argument("--seed", type=int, default=None,
                        help=f"seed of --weights random {_default('seed')}")  # fmt: skip
    parser.add_argument("--batch-size", type=int, default=None,
                        help=f"images per embedding batch {_default('batch_size')}")  # fmt: skip
    parser.add_argument("--tolerance", "--tolerance-m", dest="tolerance_m", type=float,
                        default=None, help=f"front-car lateral tolerance, m "
                        f"{_default('tolerance_m')}")  # fmt: skip
    parser.add_argument(
        "--preview-width", type=int, default=None,
        help=f"width of the JPEG previews, px {_default('preview_width')}",
    )  # fmt: skip
    parser.add_argument(
        "--no-previews",
        dest="previews",
        action="store_false",
        default=None,
        help="previews only of the embedded cameras (with --cameras none: no image work)",
    )
    parser.add_argument(
        "--regions", default=None, metavar="lead,ahead,...|none",
        help="regions of interest cut from the FRONT images at full resolution into the "
        "regions table: lead (the front car), ahead (the lane at the horizon, 60-160 m), "
        "next_left, next_right (the next lanes, 10-40 m); embedded too unless --cameras none "
        "(default: none)",
    )  # fmt: skip
    parser.add_argument(
        "--split", default=None, help="split when the file name does not say (default: unknown)"
    )
    parser.add_argument("--strict", action="store_true", default=None, help="dead letters fail")
    parser.add_argument("--force", action="store_true", default=None, help="redo done segments")
    parser.add_argument(
        "--runner", choices=["local", "dask"], default=None,
        help="local (in-process, the default) or dask (Beam's DaskRunner on a dask cluster)",
    )  # fmt: skip
    parser.add_argument(
        "--dask-address", default=None,
        help="tcp://HOST:PORT of a dask scheduler (make cluster) (default: none, a local cluster)",
    )  # fmt: skip
    parser.add_argument(
        "--dask-workers", type=int, default=None,
        help=f"workers of the local cluster {_default('dask_workers')}",
    )  # fmt: skip
    # The input layout (pipelines/waymo/layouts.py); choices from ETLConfig's field.
    parser.add_argument(
        "--format", dest="format", default=None,
        choices=list(typing.get_args(ETLConfig.model_fields["format"].annotation)),
        help="input layout: auto (each file or folder by its content), v1 (perception Frames), "
        "womd (motion dataset Scenarios), v2 (only perception v2 Parquet component folders) "
        f"{_default('format')}",
    )  # fmt: skip
    parser.add_argument(
        "--followers", default=None,
        choices=list(typing.get_args(ETLConfig.model_fields["followers"].annotation)),
        help="motion scenarios: sdc (the autonomous car's segment only) or all (also every other "
        "vehicle track with a run of valid steps as long as a dataset window, as segment "
        f"<scenario id>/<track id>; refused with --format v1 or v2) {_default('followers')}",
    )  # fmt: skip
    parser.add_argument("beam_args", nargs=argparse.REMAINDER, help="-- then Beam options")


def config_from_args(args: argparse.Namespace) -> ETLConfig:
    beam_args = [a for a in (args.beam_args or []) if a != "--"]
    overrides = {
        "input": args.input,
        "store": args.store,
        "cameras": args.cameras,
        "embedding_model": args.embedding_model,
        "weights": args.weights,
        "seed": args.seed,
        "batch_size": args.batch_size,
        "tolerance_m": args.tolerance_m,
        "preview_width": args.preview_width,
        "previews": args.previews,
        "regions": args.regions,
        "split": args.split,
        "strict": args.strict,
        "force": args.force,
        "beam_args": beam_args or None,
        "runner": args.runner,
        "dask_address": args.dask_address,
        "dask_workers": args.dask_workers,
        "format": args.format,
        "followers": args.followers,
    }
    return load_config(ETLConfig, args.config, overrides)


class _Stderr(logging.StreamHandler):
    """A handler on whatever ``sys.stderr`` is when a line is logged (not when it was made)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


def _log_progress() -> None:
    """Progress lines (logger ``drivecast.etl``) on stderr, one per segment and unit."""
    if not any(isinstance(h, _Stderr) for h in log.handlers):
        handler = _Stderr()
        handler.setFormatter(logging.Formatter("[drivecast etl] %(message)s"))
        log.addHandler(handler)
    log.setLevel(logging.INFO)
    log.propagate = False


class _Interrupt:
    """Ctrl-C during the run: Beam's worker threads see the interrupt too, log it (some 60
    lines) and end the pipeline with a RuntimeError wrapping it. The handler silences Beam's
    loggers first and the run's error is then read as the interrupt, so the user reads the
    dispatcher's one line (exit 130) and reruns the same command to resume."""

    def __init__(self) -> None:
        self.seen = False
        self._before = None

    def __enter__(self) -> _Interrupt:
        if threading.current_thread() is threading.main_thread():
            self._before = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *_exc) -> None:
        if self._before is not None:
            signal.signal(signal.SIGINT, self._before)

    def _handle(self, _signum, _frame) -> None:
        self.seen = True
        logging.getLogger("apache_beam").setLevel(logging.CRITICAL + 1)
        raise KeyboardInterrupt


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from drivecast.config import ConfigError
    from pipelines import etl
    from pipelines.dask_cluster import ClusterError, ClusterLost
    from pipelines.embedding.ids import WeightsUnavailable
    from pipelines.waymo.sources import MissingFilesystemError

    _log_progress()
    try:
        cfg = config_from_args(args)
    except ConfigError as exc:
        raise UsageError(exc) from None
    except ValidationError as exc:
        raise UsageError("; ".join(
            f"{'.'.join(str(p) for p in err['loc'])}: {err['msg']} (got {err['input']!r})"
            for err in exc.errors()
        )) from None  # fmt: skip
    if cfg.weights == "random" and cfg.cameras != "none":
        log.warning(
            "embeddings use RANDOM %s weights (seed %d): labelled in the model id, never mixed "
            "with pretrained vectors", cfg.embedding_model, cfg.seed,
        )  # fmt: skip
    mistakes = (
        WeightsUnavailable, etl.WeightsError, MissingFilesystemError, etl.StoreBusy,
        etl.StoreError, etl.BeamOptionsError, FileNotFoundError, ClusterError,
    )  # fmt: skip
    try:
        with _Interrupt() as interrupt:
            try:
                summary = etl.run(cfg)
            except Exception:
                if interrupt.seen:
                    raise KeyboardInterrupt from None
                raise
    except mistakes as exc:
        raise UsageError(exc) from None
    except (etl.StoreNotWritable, ClusterLost) as exc:
        raise RunFailed(exc) from None
    except OSError as exc:  # the environment (e.g. the store's disk) failed outside a segment
        raise RunFailed(f"the store is incomplete, rerun to finish it: {exc}") from None
    if summary.read_only:
        n = len(summary.plan.sources)
        print(f"drivecast etl: nothing to do: the {n} segment files of the input are in "
              f"{cfg.store} (read-only)")  # fmt: skip
        return 0
    etl.print_summary(summary, cfg)
    if not summary.complete:
        return 1
    # --strict judges this run: letters of segments and images it processed, not older ones.
    return 1 if cfg.strict and etl.run_dead_letters(summary, cfg) else 0
