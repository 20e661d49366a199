"""Oracle gain of the camera-only cues: LightGBM on the numeric window, with and without the
truth's cue flags appended, by grouped K-fold CV over the non-test segments.

    python benchmarks/experiments/oracle_cues.py WORK [--tars 10] [--segments-per-tar 6] [--folds 4]

Builds the *training* tars of the world ``drivecast synth --seed S --tars N
--segments-per-tar M`` would write (the same segments, byte for byte in everything but the
images: the oracle reads no image, so a constant 16 x 8 JPEG stands in for the FRONT camera,
and the validation tars, the test split, are never written or read), runs the numbers-only
ETL (``drivecast etl --cameras none --no-previews``) and builds the ``corrected`` dataset
(``drivecast dataset build``). World and store are cached under WORK, keyed by the world's
arguments and the source of ``pipelines/synthetic``, so a rerun skips them and a change of the
world rebuilds them. Every window of the non-test segments (the dataset's train and val
splits) is then predicted out of fold: K folds by segment, each fit early-stopped on a
held-out sixth of its training segments, with a lighter LightGBM than the trainer's (400
trees at most, learning rate 0.1, 63 bins: minutes, not an hour; ``--trainer-lightgbm`` uses
the trainer's settings). Two inputs are compared:

- ``numeric``: the recipe's window (10 frames x the corrected features), as the trainer's
  lightgbm sees it;
- ``oracle``: the same plus, per observed frame, the truth's four cue flags (cue_light,
  cue_far_queue, cue_indicator, cue_brake_light) and, repeated on every frame, how many
  frames ago each was first and last on in the window: what a perfect camera encoder could
  give (the summary is a function of the flags, spelled out for the trees).

It prints the MAE x (m/s^2, mean over the 5 predicted frames and the windows) of both, the
relative gain ``1 - oracle / numeric``, its 95 % interval over 2,000 bootstrap resamples of
the segments and its value per fold; and, per cue, the share of windows in which the cue is
on in an observed frame, and in which it also *precedes the numeric response*: the policy's
reaction to it (frames whose ``policy_reacting_to`` names it) is in the window's last two
observed or its predicted frames and not in the observed frames before those, so at most
0.2 s of the reaction is in the observed accelerations.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from drivecast.version import code_version
from feature_store.datasets import load_dataset
from pipelines.synthetic.policy import CUES
from pipelines.synthetic.writer import read_truth, write_world
from training.baselines import TreeBaseline

# Quicker than the trainer's lightgbm (1,000 trees at 0.05), same features and early stopping.
LIGHT_LIGHTGBM = {"n_estimators": 400, "learning_rate": 0.1, "max_bin": 63}

FLAGS = tuple(f"cue_{c}" for c in CUES)


def drivecast(*args: str) -> str:
    """Run a drivecast verb in a subprocess (this interpreter); its stdout."""
    cmd = [sys.executable, "-m", "drivecast", *args]
    print("$", " ".join(cmd[2:]), file=sys.stderr, flush=True)
    return subprocess.run(cmd, check=True, stdout=subprocess.PIPE, text=True).stdout


def blank_render(frame, road, rig, time_of_day, weather) -> dict[str, bytes]:
    """A constant small JPEG per camera: the numbers-only ETL never decodes it."""
    import cv2

    ok, buf = cv2.imencode(".jpg", np.full((8, 16, 3), 128, np.uint8))
    return {c.name: buf.tobytes() for c in rig}


def world_key(tars: int, per_tar: int, seed: int) -> str:
    """A key of everything the world's numbers depend on: its arguments and the code version
    of ``pipelines/synthetic`` (and of the Waymo writer it uses)."""
    what = [tars, per_tar, seed, code_version("pipelines.synthetic")]
    return hashlib.sha256(json.dumps(what).encode()).hexdigest()[:12]


def build(work: Path, tars: int, per_tar: int, seed: int) -> tuple[str, Path]:
    """The training tars, the store and the corrected dataset under ``work``, cached by
    ``world_key``; the dataset's path and the world's folder."""
    key = world_key(tars, per_tar, seed)
    world, store = work / f"world-{key}", work / f"store-{key}"
    done = work / f"dataset-{key}.path"
    if done.is_file():
        print(f"reusing world {world} and its dataset", file=sys.stderr)
        return done.read_text().strip(), world
    t0 = time.perf_counter()
    write_world(world, tars=tars, segments_per_tar=per_tar, seed=seed, image_width=64,
                cameras="FRONT", render=blank_render, splits=("training",))  # fmt: skip
    t1 = time.perf_counter()
    tar_paths = sorted(str(p) for p in world.glob("training_*.tar"))
    drivecast("etl", "--input", *tar_paths, "--store", str(store), "--cameras", "none",
              "--no-previews")  # fmt: skip
    t2 = time.perf_counter()
    out = drivecast("dataset", "build", "--store", str(store), "--recipe", "corrected")
    print(f"world {t1 - t0:.0f} s, etl {t2 - t1:.0f} s, dataset {time.perf_counter() - t2:.0f} s",
          file=sys.stderr)  # fmt: skip
    path = next(line.split(" ", 1)[1] for line in out.splitlines() if line.startswith("path "))
    done.write_text(path + "\n")
    return path, world


def truth_lookup(world: Path) -> tuple[dict, np.ndarray, np.ndarray]:
    """(segment, timestamp_micros) -> truth row; the flags (N, 4) bool; per row the index in
    ``CUES`` of the cue the policy reacts to (-1: none)."""
    t = read_truth(world).to_pydict()
    keys = zip(t["segment"], t["timestamp_micros"], strict=True)
    index = {key: i for i, key in enumerate(keys)}
    flags = np.stack([np.asarray(t[f], dtype=bool) for f in FLAGS], axis=1)
    code = {c: i for i, c in enumerate(CUES)}
    reacting = np.array([code.get(r, -1) for r in t["policy_reacting_to"]])
    return index, flags, reacting


def windows(path: str, world: Path):
    """x (W, T, F), y_x (W, P), segment (W,), flags (W, T, 4), precedes (W, 4) and the
    index in ``CUES`` of the cue the policy reacts to on each frame (W, T + P; -1: none) of the
    non-test windows. A cue precedes the response in a window when it is on in an observed
    frame, the policy reacts to it in the last two observed or the predicted frames, and not
    in the observed frames before those."""
    ds = load_dataset(path)
    index, flags, reacting = truth_lookup(world)
    xs, ys, segs, fl, pre, rea = [], [], [], [], [], []
    for split in ("train", "val"):
        x, y = ds.numpy(split)
        if not len(x):
            continue
        keys = ds.window_keys(split)
        past = x.shape[1]
        rows = np.array(
            [[index[(s, int(ts))] for ts in tss] for s, tss in
             zip(keys["segment"], keys["timestamp_micros"], strict=True)]
        )  # fmt: skip
        f = flags[rows[:, :past]]  # (W, T, 4)
        react = reacting[rows]  # (W, T + P)
        cue = np.arange(len(CUES))[None, None, :]
        early = (react[:, : past - 2, None] == cue).any(axis=1)
        late = (react[:, past - 2 :, None] == cue).any(axis=1)
        pre.append(f.any(axis=1) & late & ~early)
        rea.append(react)
        xs.append(x)
        ys.append(y[:, :, 0])
        segs.append(np.asarray(keys["segment"]))
        fl.append(f)
    return (np.concatenate(xs), np.concatenate(ys), np.concatenate(segs), np.concatenate(fl),
            np.concatenate(pre), np.concatenate(rea))  # fmt: skip


def oracle_inputs(x: np.ndarray, flags: np.ndarray) -> np.ndarray:
    """x with the per-frame flags and, on every frame, per cue the frames since it was first
    and last on in the window (the window's length when never): the same information as
    the flags, in a form a tree splits on directly (how long ago a light turned)."""
    past = x.shape[1]
    on = flags.any(axis=1)  # (W, C)
    first = np.where(on, past - 1 - flags.argmax(axis=1), past)
    last = np.where(on, flags[:, ::-1].argmax(axis=1), past)
    summary = np.repeat(np.concatenate([first, last], axis=1)[:, None], past, axis=1)
    return np.concatenate([x, flags, summary], axis=2).astype(np.float32)


def cv_predict(x, y, seg, folds: int, seed: int, jobs: int, **params) -> np.ndarray:
    """Out-of-fold predictions (W, P) by segment folds; each fit early-stops on a sixth of
    its training segments."""
    rng = np.random.default_rng(seed)
    names = np.unique(seg)
    fold_of = dict(zip(names, rng.permutation(len(names)) % folds, strict=True))
    fold = np.array([fold_of[s] for s in seg])
    pred = np.zeros_like(y)
    for k in range(folds):
        train_names = names[[fold_of[s] != k for s in names]]
        stop_names = set(rng.choice(train_names, max(1, len(train_names) // 6), replace=False))
        stop = np.array([s in stop_names for s in seg])
        fit_rows, stop_rows = (fold != k) & ~stop, (fold != k) & stop
        model = TreeBaseline("lightgbm", seed=seed, n_jobs=jobs, **params)
        model.fit(x[fit_rows], y[fit_rows, :, None], x[stop_rows], y[stop_rows, :, None])
        pred[fold == k] = model.predict(x[fold == k])[:, :, 0]
    return pred, fold


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("work", type=Path)
    ap.add_argument("--tars", type=int, default=10)
    ap.add_argument("--segments-per-tar", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0, help="world seed")
    ap.add_argument("--folds", type=int, default=4)
    ap.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="LightGBM threads (default 1: on a shared machine 2 threads ran 15x slower)",
    )
    ap.add_argument(
        "--trainer-lightgbm",
        action="store_true",
        help="the trainer's LightGBM settings (1,000 trees at 0.05: far slower)",
    )
    ap.add_argument("--save", type=Path, help="an .npz of the per-window errors, for analysis")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    path, world = build(args.work, args.tars, args.segments_per_tar, args.seed)
    x, y, seg, flags, precedes, react = windows(path, world)
    n_seg = len(np.unique(seg))
    print(f"{len(x)} non-test windows of {n_seg} segments ({path})")
    print("| cue | windows with it on in an observed frame | ... and preceding the response |")
    print("|---|---|---|")
    for c, name in enumerate(FLAGS):
        print(f"| {name} | {100 * flags[:, :, c].any(axis=1).mean():.1f} % | "
              f"{100 * precedes[:, c].mean():.1f} % |")  # fmt: skip
    print(f"| any | {100 * flags.any(axis=(1, 2)).mean():.1f} % | "
          f"{100 * precedes.any(axis=1).mean():.1f} % |")  # fmt: skip
    t1 = time.perf_counter()
    params = {} if args.trainer_lightgbm else LIGHT_LIGHTGBM
    print("LightGBM:", params or "the trainer's settings")
    err = {}
    for name, xin in (("numeric", x), ("oracle", oracle_inputs(x, flags))):
        pred, fold = cv_predict(xin, y, seg, args.folds, 0, args.jobs, **params)
        err[name] = np.abs(pred - y).mean(axis=1)  # (W,)
    t2 = time.perf_counter()
    if args.save:
        np.savez(args.save, seg=seg.astype(str), flags=flags, precedes=precedes, react=react,
                 y=y, **err)  # fmt: skip
    base, orc = err["numeric"].mean(), err["oracle"].mean()
    gain = 1.0 - orc / base
    rng = np.random.default_rng(0)
    names = np.unique(seg)
    rows = {s: np.flatnonzero(seg == s) for s in names}
    boots = []
    for _ in range(2000):
        idx = np.concatenate([rows[s] for s in rng.choice(names, len(names))])
        boots.append(1.0 - err["oracle"][idx].mean() / err["numeric"][idx].mean())
    lo, hi = np.percentile(boots, [2.5, 97.5])
    per_fold = [1.0 - err["oracle"][fold == k].mean() / err["numeric"][fold == k].mean()
                for k in range(args.folds)]  # fmt: skip
    print(f"CV MAE x: numeric {base:.4f}, oracle {orc:.4f} m/s^2")
    print(
        f"oracle gain {100 * gain:.1f} % [95 % segment bootstrap {100 * lo:.1f}, "
        f"{100 * hi:.1f}]; per fold " + ", ".join(f"{100 * g:.0f}" for g in per_fold)
    )
    any_pre, any_on = precedes.any(axis=1), flags.any(axis=(1, 2))
    groups = [("a cue precedes the response", any_pre)]
    groups += [(f"{name} on", flags[:, :, c].any(axis=1)) for c, name in enumerate(FLAGS)]
    groups += [("no cue on", ~any_on)]
    print("| windows | share | numeric MAE x | oracle MAE x | share of the numeric error |")
    print("|---|---|---|---|---|")
    total = err["numeric"].sum()
    for label, m in groups:
        e_n, e_o = err["numeric"][m], err["oracle"][m]
        print(f"| {label} | {100 * m.mean():.1f} % | {e_n.mean():.4f} | {e_o.mean():.4f} | "
              f"{100 * e_n.sum() / total:.0f} % |")  # fmt: skip
    print(f"wall: build {t1 - t0:.0f} s, CV {t2 - t1:.0f} s (pid {os.getpid()})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
