"""Merge evaluation runs into one table: ``python -m tdhd_rl.summarize <dir> [--out table.md]``.

Finds every ``metrics.json`` under ``dir`` (a Hydra multirun folder, or any tree of evaluation
outputs), and writes one Markdown table: a row per (checkpoint, strategy), columns per stage,
SR_e2e and the conditional rates with Wilson 95% intervals, and the mean executed length.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

__all__ = ["summarize"]


def _cell(rate: dict) -> str:
    lo, hi = rate["ci95"]
    return f"{100 * rate['value']:.1f} [{100 * lo:.0f}-{100 * hi:.0f}] (n={rate['trials']})"


def summarize(root: str | Path) -> str:
    runs = sorted(Path(root).rglob("metrics.json"))
    if not runs:
        raise FileNotFoundError(f"no metrics.json under {root}.")
    metrics = [json.loads(p.read_text()) for p in runs]
    columns = list(dict.fromkeys(k for m in metrics for k in m["rates"]))
    lines = ["| checkpoint | strategy | " + " | ".join(columns) + " | mean exec len |",
             "|" + "---|" * (len(columns) + 3)]
    for m in metrics:
        cells = [_cell(m["rates"][c]) if c in m["rates"] else "" for c in columns]
        lens = ", ".join(f"{s} {v:.1f}" for s, v in m["mean_exec_len"].items() if v is not None)
        lines.append(f"| {Path(m['checkpoint']).parent.name} | {m['strategy']} | " + " | ".join(cells) + f" | {lens} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root", type=Path)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    table = summarize(args.root)
    print(table)
    if args.out is not None:
        with tempfile.NamedTemporaryFile("w", dir=args.out.parent or ".", delete=False, suffix=".tmp") as f:
            f.write(table)
        os.replace(f.name, args.out)


if __name__ == "__main__":
    main()
