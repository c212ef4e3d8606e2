"""tdhd_rl.protocol: a sweep's cells as Hydra names their folders, their state on disk (finished,
started, another cell's, missing) and the time left."""
import json
import os
import shutil
import subprocess
import sys

import pytest

from tdhd_rl.protocol import cells, jobs, report, time_left
from tests.test_evaluate import tiny_checkpoint  # noqa: F401  (the fixture)


def test_a_study_experiment_expands_to_its_grid_and_the_command_line_narrows_it(tmp_path):
    everything = jobs(["+experiment=study_tissue_image"])
    assert len(everything) == 6 * 9  # delay x disturbances x the experiment's strategies
    narrowed = cells(["+experiment=study_tissue_image", "+delay=hold_d3", "strategy=fixed_s5,tdhd_tissue_image",
                      f"hydra.sweep.dir={tmp_path}"])
    names = sorted(c.out_dir.name for c in narrowed)
    assert names == ["+delay=hold_d3,+disturbances=eval,strategy=fixed_s5",
                     "+delay=hold_d3,+disturbances=eval,strategy=tdhd_tissue_image",
                     "+delay=hold_d3,+disturbances=none,strategy=fixed_s5",
                     "+delay=hold_d3,+disturbances=none,strategy=tdhd_tissue_image"]
    assert {c.out_dir.parent for c in narrowed} == {c.sweep_dir for c in narrowed} == {tmp_path}
    assert {c.state for c in narrowed} == {"missing"}
    assert time_left(narrowed) is None
    text = report([], narrowed)
    assert "0 of 4 cells finished, 4 to run" in text and "| +disturbances=none | · | · |" in text  # +delay is the same in all


def test_a_sweep_without_a_named_folder_is_refused():
    with pytest.raises(ValueError, match=r"hydra.sweep.dir is .*\$\{now:.*name the sweep's folder"):
        cells(["strategy=fixed_s5,fixed_s10"])


def test_the_cell_hydra_finished_is_found_and_the_others_are_told_apart(tiny_checkpoint, tmp_path):  # noqa: F811
    sweep = tmp_path / "sweep"
    common = [f"checkpoint={tiny_checkpoint}", "env=needle_reach", "env.image_size=[16,16]", "env.max_steps=30",
              "episodes=2", "chunks_per_batch=2", "threads=1", "video.episodes=0", f"hydra.sweep.dir={sweep}",
              "hydra.sweep.subdir=${hydra:job.override_dirname}"]
    subprocess.run([sys.executable, "-m", "tdhd_rl.evaluate", "--multirun", "strategy=fixed_s5", *common],
                   check=True, cwd=tmp_path, capture_output=True, timeout=600)
    found = {c.value("strategy"): c for c in cells([*common, "strategy=fixed_s5,fixed_s10"])}
    done, todo = found["fixed_s5"], found["fixed_s10"]
    assert done.state == "finished" and list(sweep.rglob("metrics.json")) == [done.out_dir / "metrics.json"]  # Hydra's folder
    assert done.wall_s == done.metrics["wall_s"] > 0 and not done.wall_from_files
    assert todo.state == "missing" and time_left([done, todo]) == done.wall_s  # no s = 10 yet: the overall median
    assert "1 of 2 cells finished, 1 to run" in report([], [done, todo])

    (todo.out_dir / ".hydra").mkdir(parents=True)  # a job that started and was killed
    assert {c.value("strategy"): c.state for c in cells([*common, "strategy=fixed_s5,fixed_s10"])}["fixed_s10"] == "started"
    shutil.copy(done.out_dir / "metrics.json", todo.out_dir / "metrics.json")  # s = 5's results in s = 10's folder
    again = {c.value("strategy"): c for c in cells([*common, "strategy=fixed_s5,fixed_s10"])}
    assert again["fixed_s10"].state == "another cell" and "['strategy']" in again["fixed_s10"].note
    assert again["fixed_s5"].state == "finished"

    metrics = json.loads((done.out_dir / "metrics.json").read_text())  # a run from before metrics had wall_s
    del metrics["wall_s"]
    (done.out_dir / "metrics.json").write_text(json.dumps(metrics))
    old = {c.value("strategy"): c for c in cells([*common, "strategy=fixed_s5"])}["fixed_s5"]
    assert old.state == "finished" and old.wall_from_files and old.wall_s > 0
    assert "from their folders' file times" in report([], [old])

    later = (old.out_dir / "metrics.json").stat().st_mtime + 60  # a later sweep kept it and rewrote .hydra
    os.utime(old.out_dir / ".hydra" / "config.yaml", (later, later))
    kept = cells([*common, "strategy=fixed_s5"])[0]
    assert kept.state == "finished" and kept.wall_s is None
    assert "1 finished cells have no wall time" in report([], [kept])


def test_the_time_left_is_each_missing_cells_strategy_median_or_the_overall_one(tmp_path):
    from tdhd_rl.protocol import Cell

    def cell(strategy, state, wall=None):
        return Cell([f"strategy={strategy}", "+delay=d0"], tmp_path / strategy, tmp_path, state, wall_s=wall)

    found = [cell("a", "finished", 10.0), cell("a", "finished", 30.0), cell("c", "finished", 100.0),
             cell("a", "missing"), cell("b", "started"), cell("c", "another cell")]
    assert time_left(found) == 20.0 + 30.0 + 100.0  # a: its median; b: none finished, every cell's; c: its own


def test_the_overview_has_a_row_per_experiment(tmp_path):
    from tdhd_rl.protocol import overview

    text = overview(["study_tissue_image_repeat", "study_needle_rtc"], [f"hydra.sweep.dir={tmp_path}"])
    assert "| study_tissue_image_repeat | " in text and "| study_needle_rtc | " in text
    assert "0 of 5 |" in text and "? (no cell finished)" in text


def test_a_bad_override_is_an_error_not_a_state(tmp_path):
    with pytest.raises(ValueError, match="episodes"):
        cells(["+experiment=study_tissue_image_repeat", "episodes=-3", f"hydra.sweep.dir={tmp_path}"])


def test_the_calibration_narrows_each_condition_to_its_s_best_and_prints_what_is_left(tmp_path, monkeypatch):
    import tdhd_rl.protocol as protocol
    from tdhd_rl.protocol import Cell, calibrated, calibrated_report, calibration_overrides
    from tests.test_study import _cell

    assert calibration_overrides(["+experiment=x", "+delay=d0", "strategy=a,b", "hydra.sweep.dir=/e"],
                                 ["+experiment=x_cal", "hydra.sweep.dir=/c", "seed=7"]) == \
        ["+experiment=x_cal", "+delay=d0", "hydra.sweep.dir=/c", "seed=7"]

    def cell(root, delay, strategy, state):
        return Cell([f"+delay={delay}", f"strategy={strategy}", "+experiment=e"], root / f"{delay}_{strategy}", root, state)

    ev, cal = tmp_path / "eval", tmp_path / "cal"
    calibration = [cell(cal, "d0", "fixed_s5", "finished"), cell(cal, "d0", "fixed_s25", "finished"),
                   cell(cal, "hold_d3", "fixed_s5", "finished"), cell(cal, "hold_d3", "fixed_s25", "started")]
    _cell(cal / "d0_fixed_s5", 5, 60, 100, split="calibration")
    _cell(cal / "d0_fixed_s25", 25, 70, 100, split="calibration")  # d0: s = 25 is best on the calibration seeds
    _cell(cal / "hold_d3_fixed_s5", 5, 90, 100, split="calibration")  # hold_d3: s = 25 has not finished
    evaluation = [cell(ev, d, s, "finished" if (d, s) == ("d0", "tdhd") else "missing")
                  for d in ("d0", "hold_d3") for s in ("fixed_s5", "fixed_s25", "tdhd")]
    monkeypatch.setattr(protocol, "cells", lambda overrides: calibration if "+experiment=e_cal" in overrides else evaluation)

    d0, held = calibrated(["+experiment=e"], ["+experiment=e_cal"])
    assert (d0.overrides, d0.s_best, [c.value("strategy") for c in d0.cells]) == (["+delay=d0"], "fixed_s25", ["fixed_s25", "tdhd"])
    assert (held.s_best, [c.value("strategy") for c in held.cells]) == (None, ["tdhd"])  # s_best not chosen yet
    evaluation[2].metrics = {"rates": {"e2e": {"value": 0.5, "trials": 100}}}  # d0's TDHD has finished
    text = calibrated_report(["+experiment=e", "hydra.sweep.dir=/e"], [d0, held])
    assert "| +delay=d0 | 2 of 2 | fixed_s25 | fixed_s25 |" in text
    assert "| +delay=hold_d3 | 1 of 2 (1 started) | not yet (calibration unfinished) | tdhd |" in text
    assert "python -m tdhd_rl.evaluate +experiment=e hydra.sweep.dir=/e +delay=d0 strategy=fixed_s25\n" in text
    assert "python -m tdhd_rl.evaluate +experiment=e hydra.sweep.dir=/e +delay=hold_d3 strategy=tdhd\n" in text

    del evaluation[0:2]  # a sweep without d0's s_best: said, not run
    assert "| +delay=d0 | 2 of 2 | fixed_s25 (not in this sweep's strategies) | - |" in \
        calibrated_report(["+experiment=e"], calibrated(["+experiment=e"], ["+experiment=e_cal"]))

    calibration[:] = calibration[2:]  # no calibration cell of d0
    with pytest.raises(ValueError, match=r"no cell of the condition \+delay=d0"):
        calibrated(["+experiment=e"], ["+experiment=e_cal"])


def test_a_study_experiment_and_its_calibration_match_condition_by_condition(tmp_path, capsys):
    from tdhd_rl.protocol import calibrated, main

    sweep = ["+experiment=study_tissue_rdt", "+delay=d0", f"hydra.sweep.dir={tmp_path / 'e'}"]
    conditions = calibrated(sweep, ["+experiment=study_tissue_rdt_calibration", f"hydra.sweep.dir={tmp_path / 'c'}"])
    assert [" ".join(c.overrides) for c in conditions] == ["+delay=d0 +disturbances=none", "+delay=d0 +disturbances=eval"]
    for c in conditions:  # nothing calibrated yet: the strategies the calibration does not sweep
        assert c.s_best is None and len(c.calibration) == 5
        assert [x.value("strategy") for x in c.cells] == ["tdhd_tissue_rdt", "temporal_ensemble"]
    main([*sweep, "--calibration", "+experiment=study_tissue_rdt_calibration", f"hydra.sweep.dir={tmp_path / 'c'}"])
    assert (f"python -m tdhd_rl.evaluate +experiment=study_tissue_rdt hydra.sweep.dir={tmp_path / 'e'} +delay=d0 "
            "+disturbances=eval strategy=tdhd_tissue_rdt,temporal_ensemble") in capsys.readouterr().out
