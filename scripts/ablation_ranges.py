#!/usr/bin/env python3
"""The per-seed ranges that results/ablations-walker's Reading quotes, from the experiment's committed files.

    python3 scripts/ablation_ranges.py [RESULTS_DIR] [--except VARIANT ...]

RESULTS_DIR: what `bsp experiment ablations-walker` wrote (default results/ablations-walker): its `pretrain.csv`
(each pretraining run's last round), `summary.json` (eval return per task, variant and step, per seed) and
`README.md` (whose fine-tuning tables hold the probabilities of improvement over BSP that the aggregate computed).
`--except VARIANT` leaves a variant out of the counts of 3 and 4 (on walker `dead-end-off`, which re-runs BSP to
the bit). Prints, with BSP (variant `bsp`) as the reference:

1. pretraining: for each metric and variant, min..max over seeds and how many seeds lie below BSP's lowest and
   above BSP's highest;
2. fine-tuning: for each task, variant and reported budget (30k, 50k, 100k), min..max of eval return over seeds;
3. at the last budget, BSP's runs and the other arms' runs (those not excepted, together), sorted;
4. every probability of improvement with its interval, which of them are clear of 0.5 (the whole interval on one
   side) and the count.

Standard library only.
"""
import csv
import json
import re
import sys
from pathlib import Path

REFERENCE = "bsp"
BUDGETS = (30000, 50000, 100000)


def fail(message):
    sys.exit(f"ablation_ranges: {message}")


def read_pretrain(path):
    """{metric: {variant: [value per seed]}} in file order."""
    if not path.is_file():
        fail(f"{path}: missing; pass the directory `bsp experiment ablations-walker` wrote")
    out = {}
    with path.open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        fail(f"{path}: no rows")
    for row in rows:
        for metric, value in row.items():
            if metric in ("variant", "seed"):
                continue
            try:
                out.setdefault(metric, {}).setdefault(row["variant"], []).append(float(value))
            except (TypeError, ValueError):
                fail(f"{path}: {metric} of {row.get('variant')} seed {row.get('seed')} is {value!r}, not a number")
    return out


def read_summary(path):
    """{(task, variant, step): [eval return per seed]}."""
    try:
        entries = json.loads(path.read_text())["entries"]
    except (OSError, ValueError, KeyError) as err:
        fail(f"{path}: not a results summary ({err})")
    return {(e["task"], e["variant"], e["step"]): e["per_seed"] for e in entries}


# A fine-tuning table cell of the probability column: `0.80 [0.40, 1.00]`.
P_CELL = re.compile(r"([0-9.]+) \[([0-9.]+), ([0-9.]+)\]")


def read_probabilities(path):
    """[(task, variant, budget label, p, lo, hi)] from the README's `P(variant > bsp)` columns."""
    if not path.is_file():
        fail(f"{path}: missing")
    out, task, labels = [], None, None
    for line in path.read_text().splitlines():
        if line.startswith("### "):
            task = line[4:].strip()
        elif line.startswith("| variant |") and "P(variant" in line:
            header = [c.strip() for c in line.strip("|").split("|")]
            labels = header[-1].split(" at ")[1].split(" / ")
        elif task and labels and line.startswith("| ") and not line.startswith("|---"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if cells[0] == REFERENCE:
                continue
            for label, cell in zip(labels, cells[-1].split(" / ")):
                m = P_CELL.fullmatch(cell.strip())
                if m:
                    out.append((task, cells[0], label, *map(float, m.groups())))
        elif not line.startswith("|"):
            labels = None if line.strip() else labels
    return out


def span(values, digits):
    return f"{min(values):.{digits}f}..{max(values):.{digits}f}"


def report(results, excepted=()):
    results = Path(results)
    lines = []
    pre = read_pretrain(results / "pretrain.csv")
    lines.append("pretraining (last round): min..max over seeds; below / above BSP's range")
    for metric, by_variant in pre.items():
        ref = by_variant.get(REFERENCE)
        if not ref:
            fail(f"pretrain.csv: no {REFERENCE} rows to compare with")
        lines.append(f"  {metric}: {REFERENCE} {span(ref, 4)} ({len(ref)} seeds)")
        for variant, values in by_variant.items():
            if variant == REFERENCE:
                continue
            below = sum(v < min(ref) for v in values)
            above = sum(v > max(ref) for v in values)
            lines.append(f"    {variant}: {span(values, 4)} ({len(values)} seeds; {below} below, {above} above)")
    summary = read_summary(results / "summary.json")
    tasks = sorted({k[0] for k in summary})
    variants = list(dict.fromkeys(k[1] for k in summary))
    lines.append("fine-tuning eval return: min..max over seeds")
    for task in tasks:
        for variant in variants:
            cells = []
            for step in BUDGETS:
                values = summary.get((task, variant, step))
                if values:
                    cells.append(f"{step // 1000}k {span(values, 1)} ({len(values)})")
            lines.append(f"  {task} {variant}: " + "; ".join(cells))
    last = max(k[2] for k in summary)
    lines.append(f"runs at {last // 1000}k, sorted")
    others = [v for v in variants if v != REFERENCE and v not in excepted]
    for group, names in ((REFERENCE, [REFERENCE]), ("other arms", others)):
        values = sorted(v for t in tasks for n in names for v in summary.get((t, n, last), []))
        lines.append(f"  {group}: {len(values)} runs: " + " ".join(f"{v:.1f}" for v in values))
    probabilities = [p for p in read_probabilities(results / "README.md") if p[1] not in excepted]
    if not probabilities:
        fail(f"{results / 'README.md'}: no probability-of-improvement table")
    clear = [p for p in probabilities if p[4] > 0.5 or p[5] < 0.5]
    left_out = f" ({', '.join(excepted)} left out)" if excepted else ""
    lines.append(
        f"probability of improvement over {REFERENCE}: {len(clear)} of {len(probabilities)} intervals clear of 0.5"
        + left_out
    )
    for task, variant, label, p, lo, hi in sorted(probabilities, key=lambda q: -max(q[4] - 0.5, 0.5 - q[5])):
        mark = " clear" if (lo > 0.5 or hi < 0.5) else ""
        lines.append(f"  {task} {variant} {label}: {p:.2f} [{lo:.2f}, {hi:.2f}]{mark}")
    return "\n".join(lines)


def main(argv):
    positional, excepted = [], []
    it = iter(argv)
    for a in it:
        if a in ("-h", "--help"):
            sys.exit(__doc__.strip().splitlines()[2].strip())
        if a == "--except":
            v = next(it, None)
            if v is None:
                fail("--except needs a variant name, e.g. --except dead-end-off")
            excepted.append(v)
        elif a.startswith("-"):
            fail(f"unknown option {a}; usage: {__doc__.strip().splitlines()[2].strip()}")
        else:
            positional.append(a)
    if len(positional) > 1:
        fail(f"one results directory, not {len(positional)}")
    print(report(positional[0] if positional else "results/ablations-walker", tuple(excepted)))


if __name__ == "__main__":
    main(sys.argv[1:])
