"""The study's cells kept in the repository: ``python -m tdhd_rl.archive <run dir> [...] --to <dir> [--events]``.

A cell of the study is a folder with ``metrics.json`` (everything :func:`tdhd_rl.summarize.load_runs`,
the tables, the pooled tests and the Pareto, delay and forest plots read), ``episodes.csv``
(one row per episode), and ``chunks.csv`` with ``<statistic>.npy`` (the chunks, for the
contact-event plot), beside videos and logs. Run folders live outside version control
(``runs/``, hours of compute each); this copies each finished cell's small files into ``--to``
(``docs/results/study`` in docs/results.md) under ``<run dir's name>/<cell folder>``, so that
``python -m tdhd_rl.study`` remakes the report from a clean clone. ``--events`` adds the chunks
of every cell that has them (a few hundred kB a cell; the event plot reads the TDHD cells').

A cell already archived is left as it is when its files are the same, and refused (the files
named) when they differ: a different run of the same cell is not overwritten unless ``--force``
says so. Unfinished cells (no ``metrics.json``) are skipped and listed.
"""
from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from tdhd_rl._io import atomic_path

__all__ = ["CELL_FILES", "archive"]

CELL_FILES = ("metrics.json", "episodes.csv")  #: what every archived cell keeps


def _files(cell: Path, events: bool) -> list[Path]:
    files = [cell / name for name in CELL_FILES if (cell / name).exists()]
    if events and (cell / "chunks.csv").exists():
        statistic = json.loads((cell / "metrics.json").read_text()).get("statistic")
        files += [cell / "chunks.csv"] + ([cell / f"{statistic}.npy"] if statistic and (cell / f"{statistic}.npy").exists() else [])
    return files


def archive(roots, to: str | Path, *, events: bool = False, force: bool = False) -> dict[str, list[Path]]:
    """Copy every finished cell under each of ``roots`` into ``to/<root name>/<cell path>``.
    Returns ``{"copied": [...], "same": [...], "unfinished": [...]}`` (cell folders in ``to``,
    and the source folders left out). Raises ``FileExistsError`` naming the archived and the new
    file where a cell is archived with different contents (``force=True`` replaces it), and
    ``FileNotFoundError`` for a root that is not a folder."""
    to = Path(to)
    out = {"copied": [], "same": [], "unfinished": []}
    plans = []
    for root in map(Path, [roots] if isinstance(roots, (str, Path)) else roots):
        if not root.is_dir():
            raise FileNotFoundError(f"archive: {root} is not a folder of study runs.")
        cells = sorted({p.parent for p in root.rglob("evaluate.log")} | {p.parent for p in root.rglob("metrics.json")})
        for cell in cells:
            if not (cell / "metrics.json").exists():
                out["unfinished"].append(cell)
                continue
            target = to / root.name / cell.relative_to(root)
            files = _files(cell, events)
            kept = [f for f in files if (target / f.name).exists()]
            differ = [f for f in kept if (target / f.name).read_bytes() != f.read_bytes()]
            if differ and not force:
                raise FileExistsError("archive: a different run of an archived cell: " + "; ".join(
                    f"{f} differs from {target / f.name}" for f in differ) + " (force=True / --force replaces it).")
            plans.append((target, [f for f in files if f not in kept] + differ))
    for target, new in plans:  # nothing copied before every cell is checked
        for f in new:
            with atomic_path(target / f.name) as tmp:
                shutil.copyfile(f, tmp)
        out["copied" if new else "same"].append(target)
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root", type=Path, nargs="+", help="folders of study runs (e.g. runs/study/tissue_image)")
    parser.add_argument("--to", type=Path, required=True, help="the archive (docs/results/study)")
    parser.add_argument("--events", action="store_true", help="also chunks.csv and the statistic (the event plot)")
    parser.add_argument("--force", action="store_true", help="replace archived cells whose files differ")
    args = parser.parse_args(argv)
    done = archive(args.root, args.to, events=args.events, force=args.force)
    for what, cells in done.items():
        print(f"{what}: {len(cells)}")
        for cell in cells:
            print(f"  {cell}")


if __name__ == "__main__":
    main()
