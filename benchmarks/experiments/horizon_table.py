"""One model's test MAE x by horizon against persist's: the ratio with its 95 % segment-bootstrap
interval, and the paired difference to each other named model (the report's statistics,
training/uncertainty.py; the report gives the MAEs and the differences to persist). For the
issue-22 targets on the world of ``make train-large``:

    python benchmarks/experiments/horizon_table.py data/large/models lstm_12 lightgbm,nn
"""

import sys

from training.evaluate import load_evaluation
from training.registry import Registry, registry_problem
from training.report import paired_difference, shared_windows, x_by_horizon
from training.uncertainty import segment_bootstrap, segment_bootstrap_ratio


def main() -> int:
    if len(sys.argv) < 3:
        print(f"usage: {sys.argv[0]} REGISTRY MODEL [OTHER,OTHER]", file=sys.stderr)
        return 2
    if problem := registry_problem(sys.argv[1]):
        print(f"error: {problem}", file=sys.stderr)
        return 2
    registry, model = Registry(sys.argv[1]), sys.argv[2]
    others = [w for w in (sys.argv[3] if len(sys.argv) > 3 else "").split(",") if w]
    entries = {name: registry.latest(name) for name in (model, "persist", *others)}
    if missing := [name for name, entry in entries.items() if entry is None]:
        print(f"error: no {missing[0]} in {sys.argv[1]} (train it first)", file=sys.stderr)
        return 2
    ev, persist = load_evaluation(entries[model]), load_evaluation(entries["persist"])
    ia, ib = shared_windows(ev, persist)
    mine, ref = x_by_horizon(ev)[ia], x_by_horizon(persist)[ib]
    ratio = segment_bootstrap_ratio(mine, ref, ev.segment[ia])
    mae = segment_bootstrap(mine, ev.segment[ia])
    base = segment_bootstrap(ref, ev.segment[ia])
    diffs = {o: paired_difference(ev, load_evaluation(entries[o]), x_by_horizon)
             for o in others}  # fmt: skip
    print(
        f"| horizon | persist | {model} | {model} / persist [95 % CI] | "
        + " | ".join(f"{model} − {o} [95 % CI]" for o in others)
        + " |"
    )
    print("|---" * (4 + len(others)) + "|")
    for h in range(len(ratio)):
        r = ratio[h]
        cells = [f"h{h + 1} ({(h + 1) / 10:.1f} s)", f"{base[h].value:.3f}", f"{mae[h].value:.3f}",
                 f"{r.value:.4f} [{r.low:.3f}, {r.high:.3f}]"]  # fmt: skip
        cells += [diffs[o][h].text(3, signed=True) for o in others]
        print("| " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
