"""Multi-camera calibration from ChArUco (or checkerboard) images.

Pipeline
--------
1. **Detection** (OpenCV contrib's ``aruco`` module): ChArUco corners per
   image with :class:`cv2.aruco.CharucoDetector` (OpenCV >= 4.7), or
   ``detectMarkers`` + ``interpolateCornersCharuco`` on older builds; a
   plain checkerboard with ``findChessboardCorners`` + ``cornerSubPix``.
   Corner ``k`` of a board of ``squares_x`` x ``squares_y`` squares is the
   inner corner in row ``k // (squares_x - 1)``, column
   ``k % (squares_x - 1)``, at ``((col + 1) s, (row + 1) s, 0)`` mm in the
   board frame (``s`` the square length), as OpenCV numbers ChArUco corners.
2. **Intrinsics** per camera: ``cv2.calibrateCamera`` on the corners of
   every image with at least ``min_corners`` non-collinear corners; images
   whose own RMS is an outlier (above ``max(3 x median, 2 px)``) are left
   out and the camera is solved again. The lens model is OpenCV's
   ``(k1, k2, p1, p2, k3)``; by default ``k3`` is held at 0 (``distortion
   = "k1k2p"``): with a few dozen views, a free ``k3`` fits the corners a
   little better but makes the radial polynomial fold back inside the
   image on wide lenses, and triangulation then has no inverse there.
3. **Extrinsics** in one world frame, the frame of the ``reference``
   camera (default the first camera given): for each pair of cameras that
   saw the board in the same frames, every shared frame proposes a
   relative pose (board -> a, board -> b); the proposal that maps the
   board's corners from camera ``a`` to camera ``b`` best over all shared
   frames (median 3-D transfer error, mm) is kept. A maximum spanning tree
   over the pairs (weight: number of shared frames) chains the relative
   poses out from the reference camera.
4. **Bundle adjustment**: every camera's pose (the reference's held at
   identity: it fixes the gauge; the board's known square length fixes
   the scale), every camera's intrinsics and distortion
   (``refine_intrinsics``), and every frame's board pose in the world are
   refined together, minimising the pixel reprojection error of all
   detected corners in all cameras: Levenberg-Marquardt on the analytic,
   sparse Jacobian (each corner depends on 6 pose, 4 + k lens and 6 board
   parameters), with a Huber loss (``robust_px``, default 3 px) applied by
   iteratively reweighted least squares.

Frame matching across cameras
-----------------------------
Image files are matched across cameras by the index their names end in,
``<anything>-<index>.<ext>`` (sleap-anipose writes
``back-02242022135224-10.jpg``: index 10, whatever the time stamp before
it); when a camera's file names do not all end that way, images are
matched by their position in name-sorted order (with a warning). For a
video, the index is the frame number. Two cameras' images with the same
index must show the board at the same instant.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from labpipe.camera import Camera, distort_normalised, distortion_jacobian, identical_poses, save_cameras
from labpipe.tomlfile import load_toml
from labpipe.errors import InputError, LabpipeError
from labpipe.lie import so3_exp, so3_log
from labpipe.lift.triangulate import _levenberg_marquardt, triangulate_points

__all__ = [
    "Board",
    "CalibrationReport",
    "CameraReport",
    "Detection",
    "adjacent_corner_distances",
    "calibrate",
    "calibrate_detections",
    "detect_board",
    "detect_images",
    "triangulate_board",
    "write_calibration",
]

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".mpg", ".mpeg", ".wmv")
_INDEX_RE = re.compile(r"-(\d+)$")
_ARUCO_SIZES = (50, 100, 250, 1000)
DISTORTION_MODELS = ("k1", "k1k2", "k1k2p", "full")


def _cv2() -> Any:
    try:
        import cv2
    except ImportError:  # pragma: no cover - depends on the environment
        raise LabpipeError(
            "calibration needs OpenCV with the contrib aruco module: pip install opencv-contrib-python-headless"
        ) from None
    if not hasattr(cv2, "aruco"):  # pragma: no cover
        raise LabpipeError("this OpenCV has no aruco module: pip install opencv-contrib-python-headless")
    return cv2


# -------------------------------------------------------------------- board
@dataclass(frozen=True)
class Board:
    """A calibration board: ChArUco (``marker_length`` set) or a plain checkerboard.

    Attributes
    ----------
    squares_x, squares_y
        Squares along the board's x (columns) and y (rows); the inner
        corners are ``(squares_x - 1) x (squares_y - 1)``.
    square_length
        Side of a square, mm (the calibration's length unit).
    marker_length
        Side of an ArUco marker, mm; ``None`` for a plain checkerboard.
    marker_bits
        Marker grid (4 for ``DICT_4X4_*``).
    dict_size
        Markers in the dictionary (50, 100, 250 or 1000).
    legacy_pattern
        OpenCV >= 4.6 changed the ChArUco layout of boards with an even
        number of rows; ``True`` selects the old layout, ``None`` (default)
        tries both on the first images and keeps the one that finds more
        corners.

    Notes
    -----
    A plain checkerboard carries no ids: OpenCV numbers its corners from
    whichever end it finds first, so two cameras may number the same board
    in opposite orders (a 180 degree ambiguity). Use ChArUco boards for
    multi-camera rigs; with a checkerboard, keep it in an orientation all
    cameras see the same way round.
    """

    squares_x: int
    squares_y: int
    square_length: float
    marker_length: float | None = None
    marker_bits: int = 4
    dict_size: int = 50
    legacy_pattern: bool | None = None

    def __post_init__(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise ValueError(f"a board needs at least 3 x 3 squares, got {self.squares_x} x {self.squares_y}")
        if not self.square_length > 0:
            raise ValueError(f"square_length must be positive, got {self.square_length}")
        if self.marker_length is not None:
            if not 0 < self.marker_length < self.square_length:
                raise ValueError(
                    f"marker_length must be between 0 and square_length ({self.square_length}), got {self.marker_length}"
                )
            if self.marker_bits not in (4, 5, 6, 7) or self.dict_size not in _ARUCO_SIZES:
                raise ValueError(
                    f"no ArUco dictionary DICT_{self.marker_bits}X{self.marker_bits}_{self.dict_size} "
                    f"(bits 4-7, sizes {', '.join(map(str, _ARUCO_SIZES))})"
                )

    @classmethod
    def from_toml(cls, path: str | Path) -> Board:
        """Read an Anipose / sleap-anipose ``board.toml``.

        Keys: ``board_x``, ``board_y`` (squares), ``square_length`` and, for
        ChArUco, ``marker_length``, ``marker_bits``, ``dict_size``;
        optionally ``board_type`` (``"charuco"`` or ``"checkerboard"``) and
        ``legacy_pattern``. Without ``marker_length`` (or with
        ``board_type = "checkerboard"``) the board is a plain checkerboard.
        An Anipose ``config.toml`` whose ``[calibration]`` table holds these
        keys is read too.
        """
        path = Path(path)
        data = load_toml(path)
        if "board_x" not in data and isinstance(data.get("calibration"), dict):
            data = data["calibration"]
        for key in ("board_x", "board_y", "square_length"):
            if key not in data:
                raise InputError(path, f"missing {key!r} (a board file has board_x, board_y, square_length, ...)")
        kind = str(data.get("board_type", "")).lower()
        if kind and kind not in ("charuco", "checkerboard", "chessboard"):
            raise InputError(path, f"board_type must be 'charuco' or 'checkerboard', not {kind!r}")
        charuco = "marker_length" in data and kind not in ("checkerboard", "chessboard")
        if kind == "charuco" and "marker_length" not in data:
            raise InputError(path, "board_type is 'charuco' but marker_length is missing")
        try:
            return cls(
                squares_x=_int(data["board_x"], "board_x", path),
                squares_y=_int(data["board_y"], "board_y", path),
                square_length=float(data["square_length"]),
                marker_length=float(data["marker_length"]) if charuco else None,
                marker_bits=_int(data.get("marker_bits", 4), "marker_bits", path),
                dict_size=_int(data.get("dict_size", 50), "dict_size", path),
                legacy_pattern=bool(data["legacy_pattern"]) if "legacy_pattern" in data else None,
            )
        except (TypeError, ValueError) as exc:
            raise InputError(path, str(exc)) from None

    @property
    def is_charuco(self) -> bool:
        return self.marker_length is not None

    @property
    def corners_x(self) -> int:
        """Inner corners per row."""
        return self.squares_x - 1

    @property
    def n_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    def object_points(self) -> NDArray[np.float64]:
        """(n_corners, 3) corner positions in the board frame, mm (z = 0)."""
        k = np.arange(self.n_corners)
        col, row = k % self.corners_x, k // self.corners_x
        return np.stack([(col + 1) * self.square_length, (row + 1) * self.square_length, np.zeros(k.size)], -1)

    def adjacent_pairs(self) -> NDArray[np.int64]:
        """(P, 2) ids of corners one square apart (horizontal and vertical neighbours)."""
        nx, ny = self.corners_x, self.squares_y - 1
        ids = np.arange(nx * ny).reshape(ny, nx)
        h = np.stack([ids[:, :-1].ravel(), ids[:, 1:].ravel()], -1)
        v = np.stack([ids[:-1, :].ravel(), ids[1:, :].ravel()], -1)
        return np.concatenate([h, v])


def _int(v: Any, key: str, path: Path) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or int(v) != v:
        raise InputError(path, f"{key} must be an integer, found {v!r}")
    return int(v)


@dataclass(frozen=True)
class Detection:
    """Board corners found in one image.

    Attributes
    ----------
    ids : (n,) int
        Corner ids (see :meth:`Board.object_points`).
    corners : (n, 2) float64
        Pixel positions (OpenCV convention: centre of the top-left pixel is 0, 0).
    """

    ids: NDArray[np.int64]
    corners: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.ids.size)


class _Detector:
    """Wraps the OpenCV detector for one board (new or old aruco API)."""

    def __init__(self, board: Board, legacy: bool = False) -> None:
        cv2 = _cv2()
        self.cv2 = cv2
        self.board = board
        self.legacy = legacy
        if not board.is_charuco:
            return
        name = f"DICT_{board.marker_bits}X{board.marker_bits}_{board.dict_size}"
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        size = (board.squares_x, board.squares_y)
        if hasattr(cv2.aruco, "CharucoDetector"):  # OpenCV >= 4.7
            self.cv_board = cv2.aruco.CharucoBoard(size, board.square_length, board.marker_length, dictionary)
            if legacy:
                self.cv_board.setLegacyPattern(True)
            self.charuco = cv2.aruco.CharucoDetector(self.cv_board)
            self.new_api = True
        else:  # pragma: no cover - old OpenCV
            self.cv_board = cv2.aruco.CharucoBoard_create(
                board.squares_x, board.squares_y, board.square_length, board.marker_length, dictionary
            )
            self.dictionary = dictionary
            self.params = cv2.aruco.DetectorParameters_create()
            self.new_api = False

    def __call__(self, image: NDArray[Any]) -> Detection | None:
        cv2 = self.cv2
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if not self.board.is_charuco:
            pattern = (self.board.corners_x, self.board.squares_y - 1)
            ok, corners = cv2.findChessboardCorners(
                gray, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
            )
            if not ok:
                return None
            corners = cv2.cornerSubPix(
                gray, corners, (5, 5), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-3)
            )
            return Detection(np.arange(self.board.n_corners), corners.reshape(-1, 2).astype(np.float64))
        if self.new_api:
            corners, ids, _, _ = self.charuco.detectBoard(gray)
        else:  # pragma: no cover - old OpenCV
            mc, mi, _ = cv2.aruco.detectMarkers(gray, self.dictionary, parameters=self.params)
            if mi is None or len(mi) == 0:
                return None
            n, corners, ids = cv2.aruco.interpolateCornersCharuco(mc, mi, gray, self.cv_board)
            if not n:
                return None
        if ids is None or len(ids) == 0:
            return None
        ids = np.asarray(ids, dtype=np.int64).ravel()
        order = np.argsort(ids)
        return Detection(ids[order], np.asarray(corners, dtype=np.float64).reshape(-1, 2)[order])


def detect_board(image: NDArray[Any], board: Board) -> Detection | None:
    """Board corners in one image (BGR or grey), or ``None`` if none were found."""
    return _Detector(board, bool(board.legacy_pattern))(image)


# --------------------------------------------------------------- image input
ImageSource = str | Path | Sequence[str | Path]


@dataclass
class _Frames:
    """One camera's images: (index, label) pairs and a way to read them."""

    camera: str
    items: list[tuple[int, str]]
    video: Path | None = None


def _list_frames(camera: str, source: ImageSource, frame_step: int) -> _Frames:
    if isinstance(source, (str, Path)):
        p = Path(source)
        if p.is_dir():
            files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                vids = sorted(f for f in p.iterdir() if f.suffix.lower() in VIDEO_SUFFIXES)
                if len(vids) == 1:
                    return _list_frames(camera, vids[0], frame_step)
                raise InputError(p, f"camera {camera!r}: no calibration images (*.jpg, *.png, ...) in this folder")
            return _list_frames(camera, files, frame_step)
        if p.suffix.lower() in VIDEO_SUFFIXES:
            if not p.exists():
                raise InputError(p, f"camera {camera!r}: video does not exist")
            cap = _cv2().VideoCapture(str(p))
            n = int(cap.get(_cv2().CAP_PROP_FRAME_COUNT))
            cap.release()
            if n <= 0:
                raise InputError(p, f"camera {camera!r}: cannot read this video (no frames)")
            return _Frames(camera, [(k, f"{p.name}#{k}") for k in range(0, n, frame_step)], video=p)
        return _list_frames(camera, [p], frame_step)
    files = [Path(f) for f in source]
    if len(files) == 1 and files[0].suffix.lower() in VIDEO_SUFFIXES:
        return _list_frames(camera, files[0], frame_step)
    if not files:
        raise InputError(f"<camera {camera}>", "no calibration images given")
    for f in files:
        if not f.exists():
            raise InputError(f, f"camera {camera!r}: image does not exist")
    matches = [_INDEX_RE.search(f.stem) for f in files]
    if all(matches):
        idx = [int(m.group(1)) for m in matches if m]
        if len(set(idx)) != len(idx):
            raise InputError(files[0].parent, f"camera {camera!r}: two images end in the same index -<n>")
        items = sorted(zip(idx, map(str, files)))
    else:
        warnings.warn(
            f"camera {camera!r}: not every image name ends in -<index>; matching frames across cameras "
            "by position in name-sorted order", stacklevel=3,
        )
        items = list(enumerate(sorted(map(str, files))))
    return _Frames(camera, items[::frame_step])


def _read_frames(frames: _Frames) -> Iterator[tuple[int, str, NDArray[Any]]]:
    cv2 = _cv2()
    if frames.video is None:
        for idx, label in frames.items:
            img = cv2.imread(label, cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise InputError(label, f"camera {frames.camera!r}: not a readable image")
            yield idx, label, img
        return
    wanted = {idx for idx, _ in frames.items}
    cap = cv2.VideoCapture(str(frames.video))
    try:
        k = 0
        last = max(wanted)
        while k <= last:
            ok, img = cap.read()
            if not ok:
                break
            if k in wanted:
                yield k, f"{frames.video.name}#{k}", cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            k += 1
    finally:
        cap.release()


def _detect_camera(frames: _Frames, board: Board, threads: int) -> tuple[dict[int, Detection], tuple[int, int], dict[int, str]]:
    """Detect the board in every image of one camera (images in parallel threads)."""
    legacy = board.legacy_pattern
    it = _read_frames(frames)
    first: list[tuple[int, str, NDArray[Any]]] = []
    for item in it:
        first.append(item)
        if len(first) >= 3:
            break
    if not first:
        raise InputError(f"<camera {frames.camera}>", "no images could be read")
    size = (int(first[0][2].shape[1]), int(first[0][2].shape[0]))
    if legacy is None:
        legacy = False
        # only boards with an even number of rows differ between the layouts
        if board.is_charuco and board.squares_y % 2 == 0:
            new, old = _Detector(board, False), _Detector(board, True)
            n_new = sum(len(new(im) or ()) for _, _, im in first)
            n_old = sum(len(old(im) or ()) for _, _, im in first)
            legacy = n_old > n_new
    det = _Detector(board, legacy)

    def run(item: tuple[int, str, NDArray[Any]]) -> tuple[int, str, Detection | None, tuple[int, int]]:
        idx, label, img = item
        return idx, label, det(img), (int(img.shape[1]), int(img.shape[0]))

    def all_items() -> Iterator[tuple[int, str, NDArray[Any]]]:
        yield from first
        yield from it

    out: dict[int, Detection] = {}
    labels: dict[int, str] = {}

    def collect(result: tuple[int, str, Detection | None, tuple[int, int]]) -> None:
        idx, label, d, sz = result
        if sz != size:
            raise InputError(label, f"camera {frames.camera!r}: image size {sz} differs from the first image's {size}")
        labels[idx] = label
        if d is not None and len(d):
            out[idx] = d

    # at most 2 images per thread in flight: a long video is never all in memory
    with ThreadPoolExecutor(max(1, threads)) as pool:
        pending: deque[Any] = deque()
        for item in all_items():
            pending.append(pool.submit(run, item))
            if len(pending) >= 2 * max(1, threads):
                collect(pending.popleft().result())
        while pending:
            collect(pending.popleft().result())
    return out, size, labels


# ------------------------------------------------------------------ reports
@dataclass
class CameraReport:
    """Calibration quality of one camera.

    Attributes
    ----------
    rms_px
        RMS reprojection error of all the camera's board corners after the
        joint refinement, px (root mean square of the 2-D error norm).
    median_px, max_px
        Median and largest corner reprojection error, px.
    n_images
        Images whose corners entered the solution.
    n_corners
        Corners that entered the solution.
    intrinsic_rms_px
        ``cv2.calibrateCamera``'s RMS for this camera alone, px.
    rejected
        Image labels left out (too few corners, collinear, or outliers).
    fold_radius_px
        Distance from the principal point (px, in the image) beyond which
        the fitted radial polynomial folds back, so pixels there cannot be
        undistorted; ``None`` when it never folds.
    """

    rms_px: float
    median_px: float
    max_px: float
    n_images: int
    n_corners: int
    intrinsic_rms_px: float
    rejected: list[str] = field(default_factory=list)
    fold_radius_px: float | None = None


@dataclass
class CalibrationReport:
    """What :func:`calibrate` found.

    Attributes
    ----------
    cameras
        Per-camera :class:`CameraReport`.
    rms_px
        RMS reprojection error over every corner of every camera, px.
    reference
        The camera whose frame is the world frame.
    tree
        Spanning-tree edges ``(parent, child, shared frames)`` used to
        initialise the poses.
    n_frames
        Board poses (time instants) in the bundle adjustment.
    detections
        ``{camera: {frame index: Detection}}`` of the images used.
    board
        The board.
    image_sizes
        ``{camera: (width, height)}``.
    optimizer
        Summary of the least-squares run (``nfev``, ``cost``, ``status``).
    """

    cameras: dict[str, CameraReport]
    rms_px: float
    reference: str
    tree: list[tuple[str, str, int]]
    n_frames: int
    detections: dict[str, dict[int, Detection]]
    board: Board
    image_sizes: dict[str, tuple[int, int]]
    optimizer: dict[str, Any]

    def summary(self) -> str:
        """A few lines for logs and benchmarks."""
        lines = [f"reference camera {self.reference}; {self.n_frames} board poses; overall RMS {self.rms_px:.3f} px"]
        for name, r in self.cameras.items():
            lines.append(
                f"  {name}: RMS {r.rms_px:.3f} px (median {r.median_px:.3f}, max {r.max_px:.2f}), "
                f"{r.n_images} images, {r.n_corners} corners; alone {r.intrinsic_rms_px:.3f} px"
            )
        return "\n".join(lines)


# ------------------------------------------------------------ calibration
def _check_options(names: list[str], reference: str | None, distortion: str, min_corners: int, what: str) -> str:
    """Validate calibration options (before any slow work); the reference camera to use."""
    if distortion not in DISTORTION_MODELS:
        raise ValueError(f"distortion must be one of {', '.join(DISTORTION_MODELS)}, not {distortion!r}")
    if min_corners < 6:
        raise ValueError("min_corners must be >= 6")
    if not names:
        raise InputError(what, "no cameras given")
    if reference is None:
        return names[0]
    if reference not in names:
        raise ValueError(f"reference camera {reference!r} is not one of {', '.join(names)}")
    return reference


def calibrate(
    images_by_camera: Mapping[str, ImageSource],
    board: Board,
    *,
    reference: str | None = None,
    distortion: str = "k1k2p",
    refine_intrinsics: bool = True,
    min_corners: int = 8,
    frame_step: int = 1,
    threads: int | None = None,
    max_iter: int = 100,
    robust_px: float | None = 3.0,
) -> tuple[dict[str, Camera], CalibrationReport]:
    """Calibrate synchronised cameras from images of a board (see the module docstring).

    Parameters
    ----------
    images_by_camera
        Per camera: a list of image files, a folder of images, or a video
        file (or a one-element list holding one). Images of different
        cameras are matched by their ``-<index>`` name suffix (video: frame
        number).
    board
        The board (:meth:`Board.from_toml`).
    reference
        Camera whose frame becomes the world frame (default: the first).
    distortion
        Lens coefficients to solve: ``"k1"``, ``"k1k2"``, ``"k1k2p"``
        (k1, k2, p1, p2; default) or ``"full"`` (adds k3); the others are 0.
    refine_intrinsics
        Refine intrinsics and distortion in the joint bundle adjustment
        (else only poses are refined).
    min_corners
        Fewest corners an image must show to be used (>= 6).
    frame_step
        Use every ``frame_step``-th image / video frame.
    threads
        Detection threads (default: CPU count).
    max_iter
        Iteration budget of the bundle adjustment (Levenberg-Marquardt).
    robust_px
        Huber threshold of the bundle adjustment, px: corners further than
        this from their reprojection count linearly, not quadratically (a
        few mis-located corners cannot pull the solution); ``None``: plain
        least squares.

    Returns
    -------
    cameras, report
        ``{name: Camera}`` in the input order (world frame = ``reference``
        camera's frame, mm), and a :class:`CalibrationReport`.

    Raises
    ------
    InputError
        Unreadable images; a camera that sees the board in fewer than 3
        usable images; a camera that never sees the board together with
        the others (the rig cannot be connected).
    """
    import scipy.sparse  # noqa: F401  (fail before the slow detection if scipy is missing)

    reference = _check_options(list(images_by_camera), reference, distortion, min_corners, "<images>")
    detections, sizes, labels = detect_images(images_by_camera, board, frame_step=frame_step, threads=threads)
    return calibrate_detections(
        detections, sizes, board, reference=reference, distortion=distortion,
        refine_intrinsics=refine_intrinsics, min_corners=min_corners, max_iter=max_iter,
        robust_px=robust_px, labels=labels,
    )


def detect_images(
    images_by_camera: Mapping[str, ImageSource], board: Board, *, frame_step: int = 1, threads: int | None = None,
) -> tuple[dict[str, dict[int, Detection]], dict[str, tuple[int, int]], dict[str, dict[int, str]]]:
    """Detect the board in every camera's images (step 1 of the module docstring).

    Returns
    -------
    detections
        ``{camera: {frame index: Detection}}`` (frames where the board was found).
    image_sizes
        ``{camera: (width, height)}``, px.
    labels
        ``{camera: {frame index: image file name (or video#frame)}}`` of every image read.
    """
    threads = threads or os.cpu_count() or 1
    detections: dict[str, dict[int, Detection]] = {}
    sizes: dict[str, tuple[int, int]] = {}
    labels: dict[str, dict[int, str]] = {}
    for name in images_by_camera:
        frames = _list_frames(name, images_by_camera[name], frame_step)
        detections[name], sizes[name], labels[name] = _detect_camera(frames, board, threads)
    return detections, sizes, labels


def calibrate_detections(
    detections: Mapping[str, Mapping[int, Detection]],
    image_sizes: Mapping[str, tuple[int, int]],
    board: Board,
    *,
    reference: str | None = None,
    distortion: str = "k1k2p",
    refine_intrinsics: bool = True,
    min_corners: int = 8,
    max_iter: int = 100,
    robust_px: float | None = 3.0,
    labels: Mapping[str, Mapping[int, str]] | None = None,
) -> tuple[dict[str, Camera], CalibrationReport]:
    """Calibrate from board corners already detected (steps 2-4 of the module docstring).

    Parameters
    ----------
    detections
        ``{camera: {frame index: Detection}}``; equal indices are the same instant.
    image_sizes
        ``{camera: (width, height)}`` in px.
    labels
        Optional ``{camera: {frame index: image name}}`` for the report.

    Other parameters and the return value are those of :func:`calibrate`.
    """
    names = list(detections)
    reference = _check_options(names, reference, distortion, min_corners, "<detections>")
    obj = board.object_points()
    sizes = {n: (int(image_sizes[n][0]), int(image_sizes[n][1])) for n in names}
    labels = {n: {**{f: f"frame {f}" for f in detections[n]}, **(dict(labels[n]) if labels and n in labels else {})}
              for n in names}
    found: dict[str, dict[int, Detection]] = {}
    rejected: dict[str, list[str]] = {}
    for name in names:
        keep: dict[int, Detection] = {}
        rejected[name] = []
        det = detections[name]
        for idx in sorted(set(labels[name]) | set(det)):
            d = det.get(idx)
            if d is None or len(d) < min_corners or _collinear(d.ids, board):
                rejected[name].append(labels[name][idx])
            else:
                keep[idx] = d
        found[name] = keep
    detections = found

    # ---- intrinsics and per-image board poses, camera by camera
    intr: dict[str, tuple[NDArray[np.float64], NDArray[np.float64], float]] = {}
    poses: dict[str, dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]]] = {}
    for name in names:
        det = detections[name]
        if len(det) < 3:
            raise InputError(
                f"<camera {name}>",
                f"the board was found (with >= {min_corners} corners) in only {len(det)} image(s) of camera {name!r}; "
                "at least 3 are needed to solve its lens",
            )
        K, D, rms, pose, drop = _calibrate_intrinsics(det, obj, sizes[name], distortion)
        for idx in drop:
            rejected[name].append(labels[name][idx])
            del det[idx]
        intr[name] = (K, D, rms)
        poses[name] = pose

    # ---- relative poses and the spanning tree
    world, tree = _initial_extrinsics(names, reference, poses, obj)

    # ---- board poses in the world: from the camera seeing most corners
    frame_ids = sorted({f for n in names for f in detections[n]})
    board_pose: dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}
    for f in frame_ids:
        seen = [(len(detections[n][f]), n) for n in names if f in detections[n]]
        _, n_best = max(seen)
        Rc, tc = world[n_best]
        Rb, tb = poses[n_best][f]
        # x_cam = Rc x_w + tc = Rb x_b + tb  ->  x_w = Rc^T (Rb x_b + tb - tc)
        board_pose[f] = (Rc.T @ Rb, Rc.T @ (tb - tc))

    cams0 = {
        n: (intr[n][0], intr[n][1], world[n][0], world[n][1]) for n in names
    }
    result = _bundle_adjust(names, reference, cams0, board_pose, detections, obj, distortion,
                            refine_intrinsics, max_iter, robust_px)
    cams_out, _, residuals, opt = result

    cameras: dict[str, Camera] = {}
    for n in names:
        K, D, R, t = cams_out[n]
        cameras[n] = Camera(name=n, size=sizes[n], matrix=K, distortion=D,
                            rotation=np.asarray(so3_log(R)), translation=t)
    reports: dict[str, CameraReport] = {}
    all_err = []
    for n in names:
        e = residuals[n]
        all_err.append(e)
        reports[n] = CameraReport(
            rms_px=float(np.sqrt(np.mean(e * e))),
            median_px=float(np.median(e)),
            max_px=float(e.max()),
            n_images=len(detections[n]),
            n_corners=int(e.size),
            intrinsic_rms_px=float(intr[n][2]),
            rejected=rejected[n],
        )
        fold = _fold_radius(cameras[n])
        reports[n].fold_radius_px = fold
        w, h = sizes[n]
        K = cameras[n].matrix
        corner = max(math.hypot(x - K[0, 2], y - K[1, 2]) for x in (0, w - 1) for y in (0, h - 1))
        if fold is not None and fold < corner:
            warnings.warn(
                f"camera {n!r}: the fitted lens model ({distortion}) folds back {fold:.0f} px from the principal "
                f"point, inside the image (corners at {corner:.0f} px); points beyond cannot be undistorted. "
                "Images with the board nearer the image corners, or fewer radial terms (distortion='k1k2p' "
                "or 'k1k2'), avoid this", stacklevel=2,
            )
    e = np.concatenate(all_err)
    pairs = identical_poses(cameras)
    if pairs:  # would mean two cameras saw exactly the same thing: not a real rig
        warnings.warn(f"calibration gave identical poses for {pairs}", stacklevel=2)
    report = CalibrationReport(
        cameras=reports,
        rms_px=float(np.sqrt(np.mean(e * e))),
        reference=reference,
        tree=tree,
        n_frames=len(frame_ids),
        detections=detections,
        board=board,
        image_sizes=sizes,
        optimizer=opt,
    )
    return cameras, report


def _fold_radius(cam: Camera) -> float | None:
    """Image radius (px from the principal point, along x) where the radial model stops increasing."""
    k1, k2, _, _, k3 = cam.distortion
    # d/dr [r (1 + k1 r^2 + k2 r^4 + k3 r^6)] = 1 + 3 k1 u + 5 k2 u^2 + 7 k3 u^3, u = r^2
    roots = np.roots([7 * k3, 5 * k2, 3 * k1, 1.0]) if k3 else (
        np.roots([5 * k2, 3 * k1, 1.0]) if k2 else (np.roots([3 * k1, 1.0]) if k1 else np.array([])))
    u = [float(r.real) for r in np.atleast_1d(roots) if abs(r.imag) < 1e-12 and r.real > 0]
    if not u:
        return None
    r = math.sqrt(min(u))
    rd = r * (1 + k1 * r ** 2 + k2 * r ** 4 + k3 * r ** 6)
    return float(rd * cam.matrix[0, 0])


def _collinear(ids: NDArray[np.int64], board: Board) -> bool:
    """True when all corners lie on one row or one column (no pose from them)."""
    col, row = ids % board.corners_x, ids // board.corners_x
    return bool(np.unique(col).size < 2 or np.unique(row).size < 2)


_FLAGS = {"k1": ("FIX_K2", "FIX_K3", "ZERO_TANGENT_DIST"), "k1k2": ("FIX_K3", "ZERO_TANGENT_DIST"),
          "k1k2p": ("FIX_K3",), "full": ()}
_FREE_DIST = {"k1": [0], "k1k2": [0, 1], "k1k2p": [0, 1, 2, 3], "full": [0, 1, 2, 3, 4]}


def _calibrate_intrinsics(
    det: dict[int, Detection], obj: NDArray[np.float64], size: tuple[int, int], model: str
) -> tuple[NDArray[np.float64], NDArray[np.float64], float, dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]], list[int]]:
    """cv2.calibrateCamera, once more without outlier images; returns K, dist, rms, poses, dropped."""
    cv2 = _cv2()
    flags = 0
    for f in _FLAGS[model]:
        flags |= getattr(cv2, f"CALIB_{f}")
    idx = sorted(det)
    dropped: list[int] = []
    for attempt in range(2):
        O = [obj[det[i].ids].astype(np.float32) for i in idx]
        I = [det[i].corners.astype(np.float32) for i in idx]
        crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10)
        rms, K, D, rv, tv, _, _, per_view = cv2.calibrateCameraExtended(O, I, size, None, None, flags=flags, criteria=crit)
        per_view = np.asarray(per_view).ravel()
        limit = max(3.0 * float(np.median(per_view)), 2.0)
        bad = [i for i, e in zip(idx, per_view) if e > limit]
        if attempt or not bad or len(idx) - len(bad) < 3:
            break
        dropped = bad
        idx = [i for i in idx if i not in bad]
    dist = np.zeros(5)
    dist[: min(5, D.size)] = np.asarray(D).ravel()[:5]
    poses = {i: (cv2.Rodrigues(r)[0], np.asarray(t, dtype=np.float64).ravel()) for i, r, t in zip(idx, rv, tv)}
    return np.asarray(K, dtype=np.float64), dist, float(rms), poses, dropped


def _initial_extrinsics(
    names: list[str], reference: str,
    poses: dict[str, dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]]], obj: NDArray[np.float64],
) -> tuple[dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]], list[tuple[str, str, int]]]:
    """World poses (R, t) of every camera, chained over a maximum spanning tree of shared frames."""
    rel: dict[tuple[str, str], tuple[NDArray[np.float64], NDArray[np.float64]]] = {}
    weight: dict[tuple[str, str], int] = {}
    for a in names:
        for b in names:
            if a >= b:
                continue
            shared = sorted(set(poses[a]) & set(poses[b]))
            if not shared:
                continue
            # per shared frame: board corners in camera a's and camera b's frames
            Ya = np.stack([obj @ poses[a][f][0].T + poses[a][f][1] for f in shared])  # (F, n, 3)
            Yb = np.stack([obj @ poses[b][f][0].T + poses[b][f][1] for f in shared])
            best, best_err = None, math.inf
            for f in shared:
                Ra, ta = poses[a][f]
                Rb, tb = poses[b][f]
                R = Rb @ Ra.T  # a -> b
                t = tb - R @ ta
                err = float(np.median(np.linalg.norm(Ya @ R.T + t - Yb, axis=-1)))
                if err < best_err:
                    best, best_err = (R, t), err
            assert best is not None
            rel[(a, b)] = best
            rel[(b, a)] = (best[0].T, -best[0].T @ best[1])
            weight[(a, b)] = weight[(b, a)] = len(shared)
    world = {reference: (np.eye(3), np.zeros(3))}
    tree: list[tuple[str, str, int]] = []
    while len(world) < len(names):
        cand = [(w, a, b) for (a, b), w in weight.items() if a in world and b not in world]
        if not cand:
            lost = [n for n in names if n not in world]
            raise InputError(
                "<calibration images>",
                f"camera(s) {', '.join(map(repr, lost))} never saw the board in the same frame (same -<index>) as "
                f"the cameras connected to {reference!r}; their poses cannot be related",
            )
        w, a, b = max(cand)
        Rab, tab = rel[(a, b)]
        Ra, ta = world[a]
        world[b] = (Rab @ Ra, Rab @ ta + tab)
        tree.append((a, b, w))
    return world, tree


def _bundle_adjust(
    names: list[str], reference: str,
    cams0: dict[str, tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]],
    board0: dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]],
    detections: dict[str, dict[int, Detection]], obj: NDArray[np.float64], model: str,
    refine_intrinsics: bool, max_iter: int, robust_px: float | None,
) -> tuple[dict[str, tuple[NDArray[np.float64], ...]], dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]],
           dict[str, NDArray[np.float64]], dict[str, Any]]:
    """Joint least squares over camera poses, intrinsics and board poses (pixel residuals)."""
    from scipy.sparse import csr_matrix

    C = len(names)
    frames = sorted(board0)
    fpos = {f: k for k, f in enumerate(frames)}
    free_d = _FREE_DIST[model]
    n_int = 4 + len(free_d) if refine_intrinsics else 0
    moving = [n for n in names if n != reference]
    mpos = {n: k for k, n in enumerate(moving)}
    off_int = 6 * len(moving)
    off_board = off_int + n_int * C

    # observations
    oc, of, oi, ox = [], [], [], []
    for ci, n in enumerate(names):
        for f, d in detections[n].items():
            oc.append(np.full(len(d), ci))
            of.append(np.full(len(d), fpos[f]))
            oi.append(d.ids)
            ox.append(d.corners)
    cam_i = np.concatenate(oc)
    frm_i = np.concatenate(of)
    pts = obj[np.concatenate(oi)]
    xy = np.concatenate(ox)
    m = cam_i.size

    x0 = np.zeros(off_board + 6 * len(frames))
    for n in moving:
        _, _, R, t = cams0[n]
        x0[6 * mpos[n]: 6 * mpos[n] + 3] = so3_log(R)
        x0[6 * mpos[n] + 3: 6 * mpos[n] + 6] = t
    K0 = np.stack([cams0[n][0] for n in names])
    D0 = np.stack([cams0[n][1] for n in names])
    if refine_intrinsics:
        for ci in range(C):
            base = off_int + n_int * ci
            x0[base: base + 4] = [K0[ci, 0, 0], K0[ci, 1, 1], K0[ci, 0, 2], K0[ci, 1, 2]]
            x0[base + 4: base + n_int] = D0[ci, free_d]
    for f in frames:
        R, t = board0[f]
        k = off_board + 6 * fpos[f]
        x0[k: k + 3] = so3_log(R)
        x0[k + 3: k + 6] = t
    ref_i = names.index(reference)

    def unpack(x: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
        rc = np.zeros((C, 3))
        tc = np.zeros((C, 3))
        for n in moving:
            ci = names.index(n)
            rc[ci] = x[6 * mpos[n]: 6 * mpos[n] + 3]
            tc[ci] = x[6 * mpos[n] + 3: 6 * mpos[n] + 6]
        if refine_intrinsics:
            block = x[off_int:off_board].reshape(C, n_int)
            f4 = block[:, :4]
            D = np.zeros((C, 5))
            D[:, free_d] = block[:, 4:]
        else:
            f4 = np.stack([[K0[c, 0, 0], K0[c, 1, 1], K0[c, 0, 2], K0[c, 1, 2]] for c in range(C)])
            D = D0
        b = x[off_board:].reshape(-1, 6)
        return rc, tc, f4, D, b[:, :3], b[:, 3:]

    ref_mask = cam_i != ref_i
    mov_k = np.array([mpos.get(n, -1) for n in names])[cam_i]

    def model_(x: NDArray[np.float64], jac: bool) -> tuple[NDArray[np.float64], Any]:
        rc, tc, f4, D, rb, tb = unpack(x)
        Rc = so3_exp(rc)
        Rb = so3_exp(rb)
        Rc_m, Rb_m = Rc[cam_i], Rb[frm_i]
        Xw = np.einsum("mij,mj->mi", Rb_m, pts) + tb[frm_i]
        Xc = np.einsum("mij,mj->mi", Rc_m, Xw) + tc[cam_i]
        z = Xc[:, 2]
        z = np.where(np.abs(z) > 1e-9, z, 1e-9)
        x_, y_ = Xc[:, 0] / z, Xc[:, 1] / z
        xd, yd = distort_normalised(x_, y_, D[cam_i])
        f = f4[cam_i]
        res = np.stack([f[:, 0] * xd + f[:, 2] - xy[:, 0], f[:, 1] * yd + f[:, 3] - xy[:, 1]], -1).ravel()
        if not jac:
            return res, None
        # d pixel / d Xc  (m, 2, 3)
        ja, jb, jc = distortion_jacobian(x_, y_, D[cam_i])
        r2 = x_ * x_ + y_ * y_
        Jd = np.stack([np.stack([ja, jb], -1), np.stack([jb, jc], -1)], -2) * f[:, :2, None]  # (m, 2, 2)
        iz = 1.0 / z
        Jn = np.zeros((m, 2, 3))
        Jn[:, 0, 0] = iz
        Jn[:, 1, 1] = iz
        Jn[:, 0, 2] = -x_ * iz
        Jn[:, 1, 2] = -y_ * iz
        JX = Jd @ Jn  # (m, 2, 3)
        blocks = []
        # camera pose: d Xc / d rc = -Rc [Xw]x Jr(rc), d Xc / d tc = I
        Jrc = -Rc_m @ _hat(Xw) @ _right_jacobian(rc)[cam_i]
        blocks.append((JX @ Jrc, 6 * mov_k[:, None] + np.arange(3), ref_mask))
        blocks.append((JX, 6 * mov_k[:, None] + 3 + np.arange(3), ref_mask))
        if refine_intrinsics:
            zero = np.zeros(m)
            jin = [np.stack([xd, zero], -1), np.stack([zero, yd], -1),
                   np.stack([np.ones(m), zero], -1), np.stack([zero, np.ones(m)], -1)]
            dd = {
                0: np.stack([x_ * r2, y_ * r2], -1), 1: np.stack([x_ * r2 * r2, y_ * r2 * r2], -1),
                2: np.stack([2 * x_ * y_, r2 + 2 * y_ * y_], -1), 3: np.stack([r2 + 2 * x_ * x_, 2 * x_ * y_], -1),
                4: np.stack([x_ * r2 ** 3, y_ * r2 ** 3], -1),
            }
            jin += [dd[k] * f[:, :2] for k in free_d]
            blocks.append((np.stack(jin, -1), off_int + n_int * cam_i[:, None] + np.arange(n_int), None))
        # board pose: d Xc / d rb = -Rc Rb [p]x Jr(rb), d Xc / d tb = Rc
        Jrb = -Rc_m @ Rb_m @ _hat(pts) @ _right_jacobian(rb)[frm_i]
        blocks.append((JX @ Jrb, off_board + 6 * frm_i[:, None] + np.arange(3), None))
        blocks.append((JX @ Rc_m, off_board + 6 * frm_i[:, None] + 3 + np.arange(3), None))
        vals, rows, cols = [], [], []
        for val, col, mask in blocks:  # val (m, 2, k), col (m, k)
            if mask is not None:
                val, col = val[mask], col[mask]
                obs_i = np.nonzero(mask)[0]
            else:
                obs_i = np.arange(m)
            k = col.shape[1]
            vals.append(val.ravel())
            rows.append(np.repeat(2 * obs_i[:, None] + np.arange(2)[None, :], k, axis=1).ravel())
            cols.append(np.repeat(col[:, None, :], 2, axis=1).ravel())
        J = csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(2 * m, x0.size))
        return res, J

    sol = _levenberg_marquardt(model_, x0, robust_px, max_iter)
    rc, tc, f4, D, rb, tb = unpack(sol.x)
    Rc = so3_exp(rc)
    out: dict[str, tuple[NDArray[np.float64], ...]] = {}
    for ci, n in enumerate(names):
        K = np.array([[f4[ci, 0], 0.0, f4[ci, 2]], [0.0, f4[ci, 1], f4[ci, 3]], [0.0, 0.0, 1.0]])
        out[n] = (K, D[ci].copy(), Rc[ci], tc[ci].copy())
    res = model_(sol.x, False)[0].reshape(-1, 2)
    err = np.linalg.norm(res, axis=1)
    per_cam = {n: err[cam_i == ci] for ci, n in enumerate(names)}
    Rb = so3_exp(rb)
    boards = {f: (Rb[k], tb[k]) for k, f in enumerate(frames)}
    opt = {"iterations": sol.iterations, "cost": sol.cost, "initial_cost": sol.initial_cost,
           "converged": sol.converged, "n_parameters": int(x0.size), "n_residuals": int(2 * m),
           "robust_px": robust_px}
    return out, boards, per_cam, opt


def _hat(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2)


def _right_jacobian(r: NDArray[np.float64]) -> NDArray[np.float64]:
    """(..., 3) Rodrigues vectors -> (..., 3, 3) right Jacobians of SO(3)'s exp.

    ``exp(r + d) = exp(r) exp(Jr(r) d)`` to first order, so
    ``d (exp(r) p) / d r = -exp(r) [p]x Jr(r)``.
    """
    th = np.linalg.norm(r, axis=-1)[..., None, None]
    small = th < 1e-6
    ts = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th * th / 24.0, (1.0 - np.cos(ts)) / (ts * ts))
    b = np.where(small, 1.0 / 6.0 - th * th / 120.0, (ts - np.sin(ts)) / (ts * ts * ts))
    K = _hat(r)
    return np.eye(3) - a * K + b * (K @ K)


# ------------------------------------------------------------- evaluation
def triangulate_board(
    cameras: Mapping[str, Camera], detections: Mapping[str, Mapping[int, Detection]], board: Board,
    frames: Sequence[int] | None = None,
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Triangulate detected board corners with a calibration (an independent check of it).

    Parameters
    ----------
    cameras
        Calibration ``{name: Camera}``; cameras without detections are skipped.
    detections
        ``{camera: {frame index: Detection}}`` (e.g. ``report.detections``,
        or detections of images the calibration did not use).
    frames
        Frame indices to use (default: every frame seen by >= 2 cameras).

    Returns
    -------
    frames : (F,)
        The frame indices.
    points : (F, n_corners, 3)
        World positions of the corners, mm; NaN where fewer than two
        cameras saw a corner.
    """
    names = [n for n in cameras if n in detections]
    if frames is None:
        frames = sorted(f for f in {f for n in names for f in detections[n]}
                        if sum(f in detections[n] for n in names) >= 2)
    frames = np.asarray(list(frames), dtype=np.int64)
    obs = np.full((len(names), frames.size, board.n_corners, 2), np.nan)
    for ci, n in enumerate(names):
        for k, f in enumerate(frames):
            d = detections[n].get(int(f))
            if d is not None:
                obs[ci, k, d.ids] = d.corners
    res = triangulate_points(obs.reshape(len(names), -1, 2), [cameras[n] for n in names], max_reprojection_px=None)
    return frames, res.points.reshape(frames.size, board.n_corners, 3)


def adjacent_corner_distances(points: NDArray[np.float64], board: Board) -> NDArray[np.float64]:
    """Distances (mm) between corners one square apart, ``(F, P)``; NaN where a corner is missing.

    ``points`` is ``(F, n_corners, 3)`` (:func:`triangulate_board`); on a
    good calibration every distance is close to ``board.square_length``.
    """
    pairs = board.adjacent_pairs()
    p = np.asarray(points, dtype=np.float64)
    return np.linalg.norm(p[:, pairs[:, 0]] - p[:, pairs[:, 1]], axis=-1)


def write_calibration(
    cameras: Mapping[str, Camera], path: str | Path, report: CalibrationReport | None = None
) -> Path:
    """Write cameras as an Anipose ``calibration.toml`` (``[cam_0]``..., ``[metadata]``), atomically.

    Anipose/aniposelib and :func:`labpipe.camera.load_cameras` read it.
    With ``report``, ``[metadata]`` records the per-camera RMS (px), the
    image counts, the reference camera and the board.
    """
    meta: dict[str, Any] = {"written_by": "labpipe.lift.calibrate"}
    if report is not None:
        b = report.board
        meta.update({
            "reference_camera": report.reference,
            "rms_px": round(report.rms_px, 6),
            "board": f"{'charuco' if b.is_charuco else 'checkerboard'} {b.squares_x}x{b.squares_y} "
                     f"square {b.square_length} marker {b.marker_length}",
            "camera_names": list(report.cameras),
            "camera_rms_px": [round(r.rms_px, 6) for r in report.cameras.values()],
            "camera_images": [r.n_images for r in report.cameras.values()],
        })
    return save_cameras(cameras, path, metadata=meta)
