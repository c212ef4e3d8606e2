"""The scripts under scripts/ run in-process (their ``main(argv)``) and write what they say."""
import importlib.util
from pathlib import Path

from PIL import Image

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def load_script(name: str):
    spec = importlib.util.spec_from_file_location(f"_script_{name}", SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_render_episode_writes_grid_and_gif(tmp_path, capsys):
    script = load_script("render_episode")
    h, w, n = 32, 48, 3
    png, gif = tmp_path / "episode.png", tmp_path / "episode.gif"
    summary = script.main([
        "--task", "needle_reach", "--seed", "0", "--image-size", str(h), str(w),
        "--frames", str(n), "--out", str(png), "--gif", str(gif),
    ])
    out = capsys.readouterr().out
    assert str(png) in out and str(gif) in out

    expected = (
        script.ROW_LABEL_W + n * w + (n + 1) * script.GAP,
        script.LABEL_H + 3 * h + 4 * script.GAP,
    )
    assert script.grid_size(n, h, w) == expected
    with Image.open(png) as im:
        assert im.size == expected
    assert summary["keyframes"][0] == 0 and summary["keyframes"][-1] == summary["outcome"]["steps"]
    assert len(summary["keyframes"]) == n

    with Image.open(gif) as im:
        assert im.n_frames > 1
        assert im.size == (3 * w + 2 * script.GAP, h)
    # atomic writes leave no temporary files behind
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episode.gif", "episode.png"]


def test_keyframes_include_first_and_last():
    script = load_script("render_episode")
    idx = script.keyframe_indices(10, 3)
    assert len(idx) == 3 and idx[0] == 0 and idx[-1] == 9 and idx == sorted(set(idx))
    assert script.keyframe_indices(177, 6)[0] == 0 and script.keyframe_indices(177, 6)[-1] == 176
    assert script.keyframe_indices(2, 6) == [0, 1]
