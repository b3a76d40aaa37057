"""Overlay videos: read back with OpenCV, frame counts, sizes, and skeleton colours at projected joints."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from labpipe.camera import Camera
from labpipe.cli.main import main
from labpipe.errors import InputError, LabpipeError
from labpipe.live.rules import CircleRegion
from labpipe.prediction import Prediction, write_prediction
from labpipe.render import (CameraView, PixelView, Style, VideoInfo, baseline_prediction, fit_ortho,
                            frame_map, prediction_errors, probe_video, read_prediction, render_overlay)
from labpipe.render.draw import ghost_steps
from labpipe.render.synthetic import synthetic_session, write_synthetic_video
from labpipe.session import Session, write_session
from labpipe.skeleton import Skeleton

STYLE = Style()
SIZE = (320, 256)


def read_frames(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    return frames


def colour_at(frame: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Median BGR of the 3x3 pixels around the pixel nearest ``uv`` (mp4v blurs single pixels)."""
    u, v = (int(round(c)) for c in uv)
    patch = frame[v - 1 : v + 2, u - 1 : u + 2].reshape(-1, 3).astype(float)
    return np.median(patch, axis=0)


def assert_colour(frame: np.ndarray, uv: np.ndarray, bgr, tol: float = 60.0) -> None:
    got = colour_at(frame, uv)
    assert np.linalg.norm(got - np.asarray(bgr, float)) < tol, (uv, got, bgr)


@pytest.fixture(scope="module")
def animal(tmp_path_factory) -> tuple[Session, Path]:
    folder = tmp_path_factory.mktemp("animal")
    s = synthetic_session(40, SIZE)
    return s, write_synthetic_video(folder / "animal.mp4", s, SIZE)


def test_canvas_overlay_reads_back_with_joint_colours(tmp_path: Path):
    s = synthetic_session(30, SIZE)
    view = fit_ortho(s.keypoints, "image", SIZE)
    res = render_overlay(s, tmp_path / "o.mp4", view)
    frames = read_frames(tmp_path / "o.mp4")
    assert res.n_frames == len(frames) == 30 and res.posed_frames == 30
    assert frames[0].shape == (SIZE[1], SIZE[0], 3)
    px = view(s.keypoints)
    for k in (0, 13, 29):
        for j in (0, 4, 8, 11, 14):
            assert_colour(frames[k], px[k, 0, j], STYLE.observed)
    # Far from the animal: the canvas colour.
    assert_colour(frames[0], np.array([SIZE[0] - 5, SIZE[1] - 5]), STYLE.background, 20)


def test_overlay_on_the_recording_itself(tmp_path: Path, animal):
    s, video = animal
    res = render_overlay(s, tmp_path / "o.avi", PixelView(SIZE), video=video)
    frames = read_frames(tmp_path / "o.avi")
    info = probe_video(video)
    assert len(frames) == res.n_frames == info.n_frames == 40
    assert frames[0].shape[:2] == (SIZE[1], SIZE[0])
    for k in (0, 20, 39):
        for j in range(0, 15, 3):
            assert_colour(frames[k], s.keypoints[k, 0, j], STYLE.observed)


def test_3d_session_through_the_rig_camera(tmp_path: Path):
    # A camera 1 m above a floor, looking down; the animal walks on the floor (mm).
    cam = Camera("top", (320, 240), [[300.0, 0, 160.0], [0, 300.0, 120.0], [0, 0, 1]],
                 distortion=[-0.05, 0.01, 0, 0, 0], rotation=[np.pi, 0, 0], translation=[0, 0, 1000.0])
    flat = synthetic_session(20, (320, 240)).keypoints - np.array([160.0, 120.0])
    kp = np.concatenate([flat * 1.5, np.zeros(flat.shape[:-1] + (1,))], axis=-1)
    sk = Skeleton.from_toml(synthetic_session(1).skeleton.to_toml().replace('units = "px"', 'units = "mm"'))
    s = Session(kp, sk, 25.0, "mm")
    write_session(s, tmp_path / "s.h5")
    rig = tmp_path / "rig.toml"
    rig.write_text('units = "mm"\n[cameras.top]\n' + "\n".join(
        f"{k} = {v}" for k, v in cam.to_anipose().items() if k != "name").replace("'", '"')
        + '\n[regions.spot]\nshape = "circle"\naxes = "xy"\ncentre = [0.0, 0.0]\nradius = 250.0\n')
    video = tmp_path / "blank.mp4"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (320, 240))
    for _ in range(20):
        w.write(np.full((240, 320, 3), 90, np.uint8))
    w.release()
    out = tmp_path / "o.mp4"
    r = CliRunner().invoke(main, ["render", str(tmp_path / "s.h5"), "--video", str(video), "--rig", str(rig),
                                  "-o", str(out)], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert "20 frames 320x240" in r.output
    frames = read_frames(out)
    assert len(frames) == 20
    px = CameraView(cam)(kp)
    assert np.isfinite(px).all()
    for k in (0, 10, 19):
        for j in (0, 5, 9, 14):
            assert_colour(frames[k], px[k, 0, j], STYLE.observed)
    # The region's rim (radius 250 mm on the floor) carries the region colour where no bone covers it.
    rim = cam.project(np.array([[250.0 * np.cos(a), 250.0 * np.sin(a), 0.0] for a in np.linspace(0, 6.2, 24)]))
    near = lambda p, c: np.linalg.norm(colour_at(frames[0], p) - np.array(c, float)) < 80  # noqa: E731
    assert sum(near(p, STYLE.region) for p in rim) >= 16   # the rest is under the animal's bones


def shifted_prediction(s: Session, shift: float, horizon: int = 6) -> Prediction:
    """A forecast for every frame: the observed pose moved right by ``shift * (h + 1)`` px."""
    last = np.arange(s.n_frames - 1)
    steps = np.arange(1, horizon + 1)[None, :, None, None, None]
    pos = s.keypoints[last][:, None] + np.array([shift, 0.0]) * steps
    return Prediction(last, steps.reshape(-1) / s.fps, pos, np.zeros(pos.shape[:3] + (0,)), s.fps)


def test_forecast_is_drawn_fading_along_its_horizon(tmp_path: Path):
    s = synthetic_session(12, (640, 480))
    s = Session(s.keypoints * 0.5 + np.array([60.0, 100.0]), s.skeleton, s.fps, "px")  # the animal stays left
    pred = shifted_prediction(s, 50.0, horizon=6)
    view = PixelView((640, 480))
    res = render_overlay(s, tmp_path / "o.mp4", view, prediction=pred, style=Style(label=False, ghosts=6))
    assert res.forecast_frames == 11
    frames = read_frames(tmp_path / "o.mp4")
    k = 5
    near, far = pred.positions[k, 0, 0], pred.positions[k, -1, 0]
    for j in (0, 8):
        assert_colour(frames[k], near[j], STYLE.predicted)
    # The farthest step is blended at fade_to over the background: between the two, nearer the background.
    got = colour_at(frames[k], far[8])
    expect = STYLE.fade_to * np.array(STYLE.predicted) + (1 - STYLE.fade_to) * np.array(STYLE.background)
    assert np.linalg.norm(got - expect) < 40, got
    # The last frame has no forecast (none was made after it).
    assert_colour(frames[-1], pred.positions[-1, 0, 0, 0] + [50.0, 0.0], STYLE.background, 30)


def test_ghost_steps_spread_and_include_the_last():
    assert ghost_steps(10, 5).tolist() == [1, 3, 5, 7, 9]
    assert ghost_steps(3, 5).tolist() == [0, 1, 2]
    assert ghost_steps(1, 5).tolist() == [0]


def test_frame_map_rule(tmp_path: Path):
    info = VideoInfo(tmp_path / "v.mp4", 25.0, 10, (64, 64))
    t = np.arange(10) / 25.0
    assert frame_map(t, 25.0, info).tolist() == list(range(10))
    # A dropped session frame (no pose recorded at 0.12 s) leaves video frame 3 undrawn.
    t_drop = np.delete(np.arange(8) / 25.0, 3)
    assert frame_map(t_drop, 25.0, info).tolist() == [0, 1, 2, -1, 3, 4, 5, 6, -1, -1]
    # Tracking began two frames into the video.
    assert frame_map(np.arange(5) / 25.0, 25.0, info, offset_s=0.08).tolist() == [-1, -1, 0, 1, 2, 3, 4, -1, -1, -1]
    with pytest.raises(InputError, match="video at 25 fps, session .* at 30 fps"):
        frame_map(np.arange(10) / 30.0, 30.0, info)
    with pytest.raises(InputError, match="more poses than frames"):
        frame_map(np.arange(11) / 25.0, 25.0, info)


def test_mismatched_video_refused_and_nothing_written(tmp_path: Path, animal):
    s, video = animal
    longer = synthetic_session(41, SIZE)
    out = tmp_path / "o.mp4"
    with pytest.raises(InputError, match="more poses than frames"):
        render_overlay(longer, out, PixelView(SIZE), video=video)
    with pytest.raises(InputError, match="320x256 px, the camera's image 640x480"):
        render_overlay(s, out, PixelView((640, 480)), video=video)
    assert list(tmp_path.iterdir()) == []


def test_prediction_file_round_trip_errors_and_mismatch(tmp_path: Path):
    s = synthetic_session(30, SIZE)
    pred = shifted_prediction(s, 2.0, horizon=4)
    path = write_prediction(pred, tmp_path / "p.h5", "bundle", "session")
    back = read_prediction(path)
    np.testing.assert_array_equal(back.positions, pred.positions)
    err = prediction_errors(s, back)
    assert err.shape == (29, 4, 1, 15)
    # Row 0 step 0 is frame 1: the forecast is frame 0 moved 2 px, so the error is |x1 - x0 - 2|-ish; check
    # against a direct computation.
    direct = np.linalg.norm(pred.positions[0, 0, 0] - s.keypoints[1, 0], axis=-1)
    np.testing.assert_allclose(err[0, 0, 0], direct)
    assert np.isnan(err[-1, 1:]).all()  # past the session's end
    zv = baseline_prediction(s, "zero_velocity", 3)
    np.testing.assert_allclose(prediction_errors(s, zv)[5, 0, 0],
                               np.linalg.norm(s.keypoints[6, 0] - s.keypoints[5, 0], axis=-1))
    other = synthetic_session(10, SIZE)
    with pytest.raises(InputError, match="forecasts start at frame 28, the session has only 10 frames"):
        render_overlay(other, tmp_path / "o.mp4", PixelView(SIZE), prediction=back)
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    with pytest.raises(InputError, match="junk.h5: cannot be read as HDF5"):
        read_prediction(tmp_path / "junk.h5")


def test_cli_errors_are_one_line(tmp_path: Path, animal):
    s, video = animal
    write_session(synthetic_session(41, SIZE), tmp_path / "long.h5")
    r = CliRunner().invoke(main, ["render", str(tmp_path / "long.h5"), "--video", str(video), "-o",
                                  str(tmp_path / "o.mp4")])
    assert r.exit_code == 1
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "animal.mp4" in lines[0], r.output
    r = CliRunner().invoke(main, ["render", str(tmp_path / "long.h5"), "-o", str(tmp_path / "o.gif")])
    assert r.exit_code == 1 and "cannot write .gif video" in r.output
    assert not (tmp_path / "o.mp4").exists()


def test_canvas_views_and_regions(tmp_path: Path):
    kp = np.zeros((4, 1, 15, 3))
    kp[..., 0] = np.linspace(0, 100, 15)
    kp[..., 2] = 50.0
    sk = Skeleton.from_toml(synthetic_session(1).skeleton.to_toml().replace('units = "px"', 'units = "mm"'))
    s = Session(kp, sk, 25.0, "mm")
    side = fit_ortho(kp, "side", (200, 100))
    px = side(kp)
    assert np.allclose(px[..., 1], 50.0)                    # z constant: the vertical middle
    assert px[0, 0, 0, 0] < px[0, 0, 14, 0]                 # x grows to the right
    top = fit_ortho(np.array([[0.0, 0.0], [10.0, 10.0]]), "top", (100, 100), margin=0.0)
    assert np.allclose(top(np.array([[0.0, 10.0], [10.0, 0.0]])), [[0, 0], [100, 100]])  # y up
    with pytest.raises(LabpipeError, match="view 'side' needs 3-D points"):
        fit_ortho(np.zeros((3, 2)), "side")
    region = CircleRegion("spot", [50.0, 0.0], 20.0)
    view = fit_ortho(np.concatenate([kp.reshape(-1, 3), [[50, -40, 50], [50, 40, 50]]]), "top", (200, 200))
    render_overlay(s, tmp_path / "o.mp4", view, regions=[region], style=Style(label=False))
    frame = read_frames(tmp_path / "o.mp4")[0]
    rim = view(np.array([[50.0, 20.0, 0.0], [50.0, -20.0, 0.0]]))
    for p in rim:
        assert_colour(frame, p, STYLE.region, 80)


@pytest.mark.parametrize("command", ["render", "report"])
def test_help_has_an_example(command: str):
    r = CliRunner().invoke(main, [command, "--help"])
    assert r.exit_code == 0 and "Example" in r.output and f"labpipe {command}" in r.output


def test_a_failure_while_drawing_leaves_nothing(tmp_path: Path, animal, monkeypatch):
    from labpipe.render import video as V

    s, path = animal

    def broken(self, frame, k):
        if k == 7:
            raise RuntimeError("drawing failed at frame 7")
        return True, False

    monkeypatch.setattr(V.Overlay, "draw", broken)
    with pytest.raises(RuntimeError, match="frame 7"):
        render_overlay(s, tmp_path / "o.mp4", PixelView(SIZE), video=path)
    assert list(tmp_path.iterdir()) == []
