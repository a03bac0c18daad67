"""``airint eval aucop``: AUC-OP (area under the online-precision curve) of scored sequences.

The i-th ``--ground-truth`` file (one interesting frame index a line) pairs with the i-th
``--scores`` file (``frame_index score`` a line).  Prints a table (or ``--json``) of
AUC-OP per sequence and the mean over sequences for each delta, and can draw the mean
online-precision curves (``--plot``).  The metric itself lives in :mod:`eval.aucop`.

Its flags are ``cli/args.py``'s ``eval_aucop``; the CLI calls :func:`run` with the parsed namespace.
"""
from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

from eval.aucop import MissingFramesWarning, evaluate_dataset

PROG = "airint eval aucop"

__all__ = ["run", "format_table", "write_plot"]  # its flags: cli/args.py eval_aucop


# --------------------------------------------------------------------------- arguments


# --------------------------------------------------------------------------- output


def _stem(path: str) -> str:
    name = Path(path).name
    return name[:-4] if name.endswith(".txt") else name


def format_table(result: dict) -> str:
    """A plain-text table of an :func:`eval.aucop.evaluate_dataset` result: one row per
    sequence and a mean row, one column per delta."""
    keys = list(result["aucop"])
    seqs = result["sequences"]
    header = ["ground truth", "scores", "frames", "interesting"] + [f"delta={k}" for k in keys]
    rows = [
        [_stem(s["ground_truth"]), _stem(s["scores"]), str(s["frames"]), str(s["interesting"])]
        + [f"{s['aucop'][k]:.4f}" for k in keys]
        for s in seqs
    ]
    rows.append([f"mean ({len(seqs)} sequence{'s' if len(seqs) != 1 else ''})", "", "", ""]
                + [f"{result['aucop'][k]:.4f}" for k in keys])
    widths = [max(len(r[c]) for r in [header] + rows) for c in range(len(header))]

    def line(cells):
        left = [cells[c].ljust(widths[c]) for c in range(2)]
        right = [cells[c].rjust(widths[c]) for c in range(2, len(cells))]
        return "  ".join(left + right).rstrip()

    out = []
    p = result.get("parameters")
    if p:
        out.append(f"AUC-OP (tol={p['tol']}, min_object={p['min_object']}, resolution={p['resolution']})")
    out.append(line(header))
    out.append("  ".join("-" * w for w in widths))
    out.extend(line(r) for r in rows[:-1])
    out.append("  ".join("-" * w for w in widths))
    out.append(line(rows[-1]))
    return "\n".join(out)


def write_plot(result: dict, path) -> None:
    """Write the mean online-precision curves of ``result`` (one line per delta, AUC-OP in
    the legend) as a PNG, with matplotlib's Agg canvas (no display, no pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5, 5), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for key, curve in result["curves"].items():
        x = [i / (len(curve) - 1) for i in range(len(curve))]
        ax.plot(x, curve, label=rf"$\delta$={key} (AUC-OP {result['aucop'][key]:.3f})")
    n = len(result["sequences"])
    tol = result.get("parameters", {}).get("tol")
    ax.set_title(f"Online precision, mean of {n} sequence{'s' if n != 1 else ''}"
                 + (f" (tol={tol})" if tol is not None else ""))
    ax.set_xlabel("window length / sequence length")
    ax.set_ylabel("fraction of interesting frames detected")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(True, alpha=0.4)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, format="png")


# --------------------------------------------------------------------------- entry point


def _error(message: str) -> None:
    print(f"{PROG}: error: {message}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    """Evaluate, print the table or JSON, optionally plot; return the exit code
    (0 ok, 2 bad input: unpaired/missing/malformed files or parameters, 1 plot not written)."""
    gts, scores = list(args.ground_truth), list(args.scores)
    if len(gts) != len(scores):
        _error(f"{len(gts)} --ground-truth file(s) but {len(scores)} --scores file(s); "
               "the i-th ground-truth file pairs with the i-th scores file")
        return 2
    for flag, paths in (("--ground-truth", gts), ("--scores", scores)):
        for p in paths:
            if not Path(p).is_file():
                _error(f"{flag}: no such file: {p}")
                return 2
    if args.plot is not None and not Path(args.plot).resolve().parent.is_dir():
        _error(f"--plot: directory does not exist: {Path(args.plot).parent}")
        return 2

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", MissingFramesWarning)
        try:
            result = evaluate_dataset(list(zip(gts, scores)), deltas=args.delta, tol=args.tol,
                                      min_object=args.min_object, resolution=args.resolution)
        except (OSError, ValueError) as exc:
            _error(str(exc))
            return 2
    for w in caught:
        if issubclass(w.category, MissingFramesWarning):
            print(f"{PROG}: warning: {w.message}", file=sys.stderr)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)

    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(format_table(result))

    if args.plot is not None:
        try:
            write_plot(result, args.plot)
        except (OSError, ValueError) as exc:
            _error(f"--plot: could not write {args.plot}: {exc}")
            return 1
    return 0
