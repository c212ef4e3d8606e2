"""The study's cells kept in the repository (tdhd_rl.archive): what is copied, what is refused,
and that the report reads the archive as it reads the runs."""
import json

import pytest

from tdhd_rl.archive import archive, main
from tdhd_rl.summarize import load_runs, summarize
from tests.test_evaluate import _metrics


def _fixed(s):
    return {"_target_": "tdhd_rl.transforms.FixedHorizon", "s": s, "num_samples": 1}


def _study(root):
    """Two finished cells (one with its chunks and statistic), one unfinished, a video."""
    a, b = root / "strategy=fixed_s5", root / "strategy=tdhd"
    _metrics(a, "FixedHorizon(s=5, num_samples=1)", (9, 4), 10, config=_fixed(5), replans=40.0)
    _metrics(b, "TDHDTransform(s_min=5, s_max=25)", (10, 7), 10, replans=12.0,
             config={"_target_": "tdhd_rl.transforms.TDHDTransform", "s_min": 5, "s_max": 25})
    metrics = json.loads((b / "metrics.json").read_text())
    (b / "metrics.json").write_text(json.dumps({**metrics, "statistic": "divergence"}))
    for cell in (a, b):
        (cell / "episodes.csv").write_text("episode,reach\n0,True\n")
        (cell / "evaluate.log").write_text("log\n")
        (cell / "videos").mkdir()
        (cell / "videos" / "env0_episode0.gif").write_bytes(b"GIF89a")
    (b / "chunks.csv").write_text("episode,start_step,exec_len\n0,0,5\n")
    (b / "divergence.npy").write_bytes(b"\x93NUMPY")
    (root / "strategy=fixed_s25").mkdir()
    (root / "strategy=fixed_s25" / "evaluate.log").write_text("running\n")  # no metrics.json yet
    return a, b


def test_archive_keeps_the_small_files_and_the_report_reads_them(tmp_path):
    a, b = _study(tmp_path / "runs" / "tissue_image")
    to = tmp_path / "archive"
    done = archive([tmp_path / "runs" / "tissue_image"], to)
    kept = to / "tissue_image"
    assert sorted(p.name for p in done["copied"]) == ["strategy=fixed_s5", "strategy=tdhd"]
    assert done["unfinished"] == [tmp_path / "runs" / "tissue_image" / "strategy=fixed_s25"]
    assert sorted(p.name for p in (kept / "strategy=tdhd").iterdir()) == ["episodes.csv", "metrics.json"]
    assert not (kept / "strategy=fixed_s25").exists()
    # the report from the archive is the report from the runs
    assert summarize(kept) == summarize(tmp_path / "runs" / "tissue_image")
    assert [r["rates"] for r in load_runs(kept)] == [r["rates"] for r in load_runs(a.parent)]
    # --events adds the chunks and the statistic where there are chunks
    archive(a.parent, to, events=True)
    assert sorted(p.name for p in (kept / "strategy=tdhd").iterdir()) == ["chunks.csv", "divergence.npy", "episodes.csv", "metrics.json"]
    assert sorted(p.name for p in (kept / "strategy=fixed_s5").iterdir()) == ["episodes.csv", "metrics.json"]


def test_archive_refuses_a_different_run_of_an_archived_cell(tmp_path, capsys):
    a, b = _study(tmp_path / "tissue_image")
    to = tmp_path / "archive"
    archive(a.parent, to)
    again = archive(a.parent, to)  # the same files: nothing to do
    assert again["copied"] == [] and len(again["same"]) == 2
    before = (to / "tissue_image" / "strategy=fixed_s5" / "metrics.json").read_text()
    _metrics(a, "FixedHorizon(s=5, num_samples=1)", (10, 9), 10, config=_fixed(5))  # a re-run, other outcomes
    (b / "episodes.csv").write_text("episode,reach\n0,False\n")
    with pytest.raises(FileExistsError, match=r"strategy=fixed_s5/metrics.json differs from .*archive/tissue_image"):
        archive(a.parent, to)
    # refused as a whole: not even the other cell's changed file was copied
    assert (to / "tissue_image" / "strategy=fixed_s5" / "metrics.json").read_text() == before
    assert (to / "tissue_image" / "strategy=tdhd" / "episodes.csv").read_text() == "episode,reach\n0,True\n"
    main([str(a.parent), "--to", str(to), "--force"])
    assert "copied: 2" in capsys.readouterr().out
    assert json.loads((to / "tissue_image" / "strategy=fixed_s5" / "metrics.json").read_text())["rates"]["e2e"]["successes"] == 9
    with pytest.raises(FileNotFoundError, match="nowhere is not a folder of study runs"):
        archive(tmp_path / "nowhere", to)


def test_the_archived_cells_are_of_the_shipped_checkpoints():
    """Every cell kept in docs/results/study loads, and was run with the checkpoint now shipped
    (a re-made checkpoint makes its archived cells stale: re-run them)."""
    import hashlib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    cells = sorted((root / "docs" / "results" / "study").rglob("metrics.json"))
    if not cells:
        pytest.skip("no archived cells")
    runs = load_runs(root / "docs" / "results" / "study")
    assert sum(len(r["dirs"]) for r in runs) == len(cells)
    digests = {}
    for path in cells:
        cell = json.loads(path.read_text())["cell"]
        shipped = root / cell["checkpoint"]
        assert shipped.exists(), f"{path}: its checkpoint {cell['checkpoint']} is not in the repository"
        if shipped not in digests:
            digests[shipped] = hashlib.sha256(shipped.read_bytes()).hexdigest()
        assert cell["checkpoint_sha256"] == digests[shipped], f"{path}: run with another {cell['checkpoint']} than the one shipped"
