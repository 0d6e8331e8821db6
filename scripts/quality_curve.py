"""Quality per CPU-hour of a training run: its validation rows against training time.

    python scripts/quality_curve.py runs/v3/log.csv
    git show 08717da:runs/default/log.csv | python scripts/quality_curve.py -   # v0.1's run

Reads a run's ``log.csv`` (``ipfn_fast.train``) and prints a markdown table with one row
per validation: step, hours of training-step time (``train_seconds``: the wall time of the
optimiser steps on the cores the run had, validation excluded), and the validation value:
``val_score`` (mean CD(filtered) / CD(noisy) over the run's settings; lower is better) or,
in logs of version 0.1, ``val_cd`` (x 1e5); runs with a moving average of the weights
(``--ema``) also get the raw weights' score (``val_score_raw``). ``--detail`` adds the
learning rate and each validation setting's mean CD (x 1e5, the ``val_cd_*`` columns, in
the log's order), the model card's tables. The last line says whether the curve has
flattened: no gain over the last fifth of the steps.
"""

from __future__ import annotations

import argparse
import csv
import sys


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log", help="a run's log.csv, or - for standard input")
    parser.add_argument("--detail", action="store_true",
                        help="also print the learning rate and each setting's CD x 1e5")
    args = parser.parse_args()
    source = sys.stdin if args.log == "-" else open(args.log, newline="")  # noqa: SIM115
    with source:
        rows = list(csv.DictReader(source))
    if not rows:
        raise SystemExit(f"{args.log}: no rows")
    column = "val_score" if "val_score" in rows[0] else "val_cd"
    if column not in rows[0]:
        raise SystemExit(f"{args.log}: no val_score or val_cd column")
    scale = 1e5 if column == "val_cd" else 1.0
    validated = [r for r in rows if r.get(column)]
    if not validated:
        raise SystemExit(f"{args.log}: no validation rows")
    points = [(int(r["step"]), float(r["train_seconds"]) / 3600, float(r[column]) * scale)
              for r in validated]
    has_raw = any(r.get("val_score_raw") for r in validated)
    settings = [c for c in rows[0] if c.startswith("val_cd_")] if args.detail else []
    head = ["step", "hours", *(["lr"] if args.detail else []),
            "validation CD x 1e5" if column == "val_cd" else "validation score",
            *(["raw weights"] if has_raw else []),
            *([f"CD x 1e-5 ({' / '.join(c[len('val_cd_'):] for c in settings)})"]
              if settings else [])]
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for r, (step, hours, value) in zip(validated, points):
        cells = [str(step), f"{hours:.2f}", *([f"{float(r['lr']):g}"] if args.detail else []),
                 f"{value:.3f}"]
        if has_raw:
            cells.append(f"{float(r['val_score_raw']):.3f}" if r.get("val_score_raw") else "")
        if settings:
            cells.append(" / ".join(f"{float(r[c]) * 1e5:.2f}" if r.get(c) else "-"
                                    for c in settings))
        print("| " + " | ".join(cells) + " |")
    last_step = points[-1][0]
    cut = last_step - last_step / 5
    before = min((v for s, _, v in points if s <= cut), default=None)
    after = min(v for s, _, v in points if s > cut)
    if before is None:
        print("\ntoo few validations to judge the last fifth")
    else:
        verdict = "flattened" if after >= before else "still improving"
        print(f"\nbest before step {cut:.0f}: {before:.3f}; best after: {after:.3f}: {verdict}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
