"""Novel AP50 of `eval fsod` result files against a reference, run by run: the same shot draw (seed), method and
shot count, so the shot draw's own spread (the largest part of the variance) cancels out.

    .venv/bin/python bench/crop_variants/compare.py --ref REF.json [...] --runs VARIANT.json [...]

One table row per file, method and shot count: the file's mean over the seeds both have, the reference's mean
over the same seeds, the mean difference and its standard error, and the lowest base AP50 after a run.
"""
import argparse
import collections
import json
import math
from pathlib import Path


def load(path):
    """(the file's model id, its runs by (method, shots, seed))."""
    data = json.loads(Path(path).read_text())
    return data.get("model_id", "?"), {(r["method"], r["shots"], r["seed"]): r for r in data["runs"]}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ref", nargs="+", required=True, help="reference result files (their runs are pooled)")
    p.add_argument("--runs", nargs="+", required=True, help="result files to compare, one row group each")
    args = p.parse_args()
    ref = {}
    for path in args.ref:
        ref.update(load(path)[1])
    print("| file | model id | method | shots | seeds | novel AP50 | reference | difference ± s.e. | base AP50 after, lowest |")
    print("|---|---|---|---|---|---|---|---|---|")
    for path in args.runs:
        model, variant = load(path)
        pairs = collections.defaultdict(list)
        for key, r in sorted(variant.items()):
            if key in ref:
                pairs[key[:2]].append((r["final"]["AP50"], ref[key]["final"]["AP50"], r["base_after"]["AP50"]))
        for (method, shots), rows in sorted(pairs.items()):
            n = len(rows)
            diff = [a - b for a, b, _ in rows]
            mean = sum(diff) / n
            se = math.sqrt(sum((d - mean) ** 2 for d in diff) / (n - 1) / n) if n > 1 else float("nan")
            print(f"| {Path(path).name} | {model} | {method} | {shots} | {n} | {sum(a for a, _, _ in rows) / n:.2f} "
                  f"| {sum(b for _, b, _ in rows) / n:.2f} | {mean:+.2f} ± {se:.2f} | {min(c for _, _, c in rows):.1f} |")


if __name__ == "__main__":
    main()
