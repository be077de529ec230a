"""cortexwarp show: the frames drawn are the ray caster's pictures of the stored frames, with
the colour bar and the frame's caption burned in; GIF, PNG and MP4; bad input."""

import numpy as np
import pytest
from PIL import Image

import cortexwarp as cw
from cortexwarp import show as S
from cortexwarp.render import colorbar, render

FRAMES, SIZE = 3, (160, 120)


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("show") / "run"
    scene = cw.Scene(mesh={"phantom": {"subdivisions": 1}}, solver={"frames": FRAMES, "steps_per_frame": 20}, output={"formats": []})
    cw.run(scene, out=out, device="cpu")
    return out


def expected_surface(run_folder, frame, color, view, selected):
    with cw.open_run(run_folder) as run:
        look = S._look(run, color, selected)
        values = S._values(run, color, frame)
        return look, render(
            run.positions[frame], run.faces, values, camera=view, width=SIZE[0], height=SIZE[1],
            extent=look.extent, center=look.center, value_range=look.value_range, cmap=look.cmap, device="cpu",
        )


@pytest.mark.parametrize("color,view", [("mean_curvature", "lateral"), ("displacement", "dorsal")])
def test_png_is_the_ray_casters_picture_with_bar_and_caption(run_folder, tmp_path, color, view, device):
    out = tmp_path / "frame.png"
    assert S.show(run_folder, out, frames="1", color=color, view=view, size=SIZE, device=device) == out
    image = np.asarray(Image.open(out).convert("RGB"))
    assert image.shape == (SIZE[1], SIZE[0] + S.BAR_WIDTH, 3)
    look, surface = expected_surface(run_folder, 1, color, view, range(1, 2))
    caption = np.zeros(SIZE[::-1], dtype=bool)
    caption[: max(12, SIZE[1] // 32) + 12, :] = True  # the caption's rows at the top
    # Below the caption, the picture is the ray caster's, to float32 rounding on another device.
    tolerance = 0 if device == "cpu" else 2
    picture = image[:, : SIZE[0]]
    assert np.abs(picture[~caption].astype(int) - surface[~caption].astype(int)).max() <= tolerance
    assert np.any(picture[caption] != surface[caption])  # something is burned in
    bar = colorbar(cmap=look.cmap, width=20, height=SIZE[1] // 2)
    top = (SIZE[1] - SIZE[1] // 2) // 2
    np.testing.assert_array_equal(image[top : top + SIZE[1] // 2, SIZE[0] + 10 : SIZE[0] + 30], bar)


def test_gif_has_one_frame_per_selected_frame_and_each_caption_differs(run_folder, tmp_path):
    out = tmp_path / "fold.gif"
    S.show(run_folder, out, frames="0:4:2", size=SIZE, device="cpu")
    gif = Image.open(out)
    pictures = []
    for i in range(gif.n_frames):
        gif.seek(i)
        pictures.append(np.asarray(gif.convert("RGB")))
    assert len(pictures) == 2 and pictures[0].shape == (SIZE[1], SIZE[0] + S.BAR_WIDTH, 3)
    assert np.any(pictures[0][:20] != pictures[1][:20])  # frame 0 and frame 2 captions


def test_mp4_through_the_video_extra(run_folder, tmp_path):
    imageio = pytest.importorskip("imageio")
    pytest.importorskip("imageio_ffmpeg")
    out = tmp_path / "fold.mp4"
    assert S.main([str(run_folder), "--out", str(out), "--size", "160x120", "--device", "cpu"]) == 0
    reader = imageio.get_reader(out)
    assert reader.count_frames() == FRAMES + 1
    assert reader.get_data(0).shape == (128, 256, 3)  # 160 + BAR_WIDTH by 120, padded to multiples of 16


def test_missing_video_extra_names_the_pip_command(run_folder, tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import fails as if not installed
    with pytest.raises(cw.CortexwarpError, match=r"pip install 'cortexwarp\[video\]'"):
        S.show(run_folder, tmp_path / "fold.mp4", size=SIZE, device="cpu")
    assert not (tmp_path / "fold.mp4").exists()


@pytest.mark.parametrize(
    "args,message",
    [
        (["--out", "x.avi"], "unknown file type"),
        (["--frames", "7:9"], "selects no frame"),
        (["--frames", "a:b"], "is not A:B"),
        (["--size", "10x10"], "--size"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(run_folder, tmp_path, capsys, args, message):
    args = [a.replace("x.avi", str(tmp_path / "x.avi")) for a in args]
    assert S.main([str(run_folder), *args, "--device", "cpu"]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not list(tmp_path.iterdir())


def test_frame_selection_follows_slice_rules():
    assert list(S.parse_frames(None, 5)) == [0, 1, 2, 3, 4]
    assert list(S.parse_frames("1:3", 5)) == [1, 2]
    assert list(S.parse_frames(":", 5)) == [0, 1, 2, 3, 4]
    assert list(S.parse_frames("-2:", 5)) == [3, 4]
    assert list(S.parse_frames("-1", 5)) == [4]
    assert list(S.parse_frames("::2", 5)) == [0, 2, 4]
