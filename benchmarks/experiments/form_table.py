"""Every registered version of the named models on one dataset: its target form and loss (and
how they were chosen), validation MAE x of the chosen form, and test MAE x with a 95 %
segment-bootstrap CI and the paired difference to persist's (the report's statistics,
training/uncertainty.py). Train the searched models and the paper's form first, e.g.

    drivecast train --store S --models M --model persist,zero,lightgbm,nn,lstm_12 --threads 1
    drivecast train --store S --models M --model lightgbm,nn,lstm_12 --target absolute \\
        --loss mse --threads 1
    python benchmarks/experiments/form_table.py M persist,zero,lightgbm,nn,lstm_12
"""

import sys

from training.evaluate import load_evaluation
from training.registry import Registry
from training.report import paired_difference
from training.uncertainty import segment_bootstrap


def main() -> None:
    registry, names = Registry(sys.argv[1]), sys.argv[2].split(",")
    persist = load_evaluation(registry.latest("persist"))
    print("| model | version | target / loss | chosen by | val MAE x | test MAE x [95 % CI] "
          "| Δ vs persist [95 % CI] |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for name in names:
        for entry in registry.versions(name):
            meta, ev = entry.meta(), load_evaluation(entry)
            mae = segment_bootstrap(ev.window_errors(), ev.segment)[0]
            form = f"{meta.get('target_form', '–')} / {meta.get('loss', '–')}"
            form += (" + highway" if meta.get("highway") else "") + _settings(meta.get("settings"))
            search = meta.get("form_search")
            if search:
                chosen = min(search, key=lambda c: c["val_mae"])  # what the search kept
                how, val = f"validation ({len(search)} fits)", f"{chosen['val_mae_x']:.3f}"
            else:
                how, val = ("given" if "target_form" in meta else "–"), "–"
            diff = "–"
            if name != "persist":
                d = paired_difference(ev, persist)[0]
                diff = d.text(3, signed=True) + ("" if d.excludes_zero else " (within noise)")
            print(f"| {name} | {entry.version} | {form} | {how} | {val} | {mae.text(3)} | {diff} |")
    for name in names:
        for entry in registry.versions(name):
            for c in entry.meta().get("form_search") or []:
                hw = "+highway" if c.get("highway") else ""
                print(f"{name} {entry.version} {c['target_form']}/{c['loss']}{hw}"
                      f"{_settings(c.get('settings'))}: "
                      f"val MAE {c['val_mae']:.4f}, x {c['val_mae_x']:.4f}")  # fmt: skip


def _settings(settings: dict | None) -> str:
    return "".join(f" {k}={v}" for k, v in (settings or {}).items())


if __name__ == "__main__":
    main()
