"""Stereo calibration from chessboard pairs, rectification, and the stereo.yaml file (OpenCV FileStorage).

Convention (OpenCV's ``stereoCalibrate``): X_right = R X_left + T, metres when the square size is in metres.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..io.images import read_gray

REQUIRED = ("K1", "D1", "K2", "D2", "R", "T")


@dataclass(frozen=True, eq=False)
class StereoCalibration:
    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    image_size: tuple[int, int]  # (width, height)
    E: np.ndarray | None = None
    F: np.ndarray | None = None
    R1: np.ndarray | None = None
    R2: np.ndarray | None = None
    P1: np.ndarray | None = None
    P2: np.ndarray | None = None
    Q: np.ndarray | None = None
    rms: float | None = None
    per_view_errors: np.ndarray | None = None  # (views, 2) left, right RMS in pixels
    views: tuple[str, ...] = ()
    rejected: tuple[str, ...] = ()
    epipolar_median_px: float | None = None  # median |y_left - y_right| of the rectified corners (calibration)
    extra: dict = field(default_factory=dict)

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.T))

    def rectified(self, alpha: float = 0.0) -> "StereoCalibration":
        """The same calibration with R1, R2, P1, P2, Q computed (cv2.stereoRectify, zero disparity at infinity)."""
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(self.K1, self.D1, self.K2, self.D2, self.image_size, self.R,
                                                    self.T, flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha)
        from dataclasses import replace

        return replace(self, R1=R1, R2=R2, P1=P1, P2=P2, Q=Q)


def parse_board(text: str) -> tuple[int, int]:
    """'9x6' -> (9, 6) inner corners."""
    try:
        cols, rows = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise InputError(f"board: expected COLSxROWS of inner corners, e.g. 9x6, got {text!r}") from None
    if cols < 2 or rows < 2:
        raise InputError(f"board: need at least 2x2 inner corners, got {text!r}")
    return cols, rows


def find_corners(gray: np.ndarray, board: tuple[int, int]) -> np.ndarray | None:
    """Chessboard inner corners (N, 1, 2) float32 refined to sub-pixel, or None when the board is not found."""
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, board, flags=flags)
    if not found:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    return cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), criteria)


def _object_points(board: tuple[int, int], square: float) -> np.ndarray:
    cols, rows = board
    grid = np.zeros((rows * cols, 3), np.float32)
    grid[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square
    return grid


def calibrate_stereo(left: list[str | os.PathLike], right: list[str | os.PathLike], board: tuple[int, int],
                     square_m: float, *, max_view_error_px: float = 1.0, min_views: int = 5,
                     log=print) -> StereoCalibration:
    """Calibrate a stereo rig from chessboard image pairs (same order in ``left`` and ``right``).

    Each camera is calibrated alone, then ``cv2.stereoCalibrate`` refines both with the intrinsics fixed.
    Views whose RMS reprojection error exceeds ``max_view_error_px`` and three times the median are
    dropped and the calibration is run again (reported in ``rejected``).
    """
    if not square_m > 0:
        raise InputError(f"square size: must be a positive length in metres, got {square_m}")
    if len(left) != len(right):
        raise InputError(f"{len(left)} left images but {len(right)} right images; pairs must match")
    if not left:
        raise InputError("no calibration images (the left and right patterns matched nothing)")
    objp = _object_points(board, square_m)
    views, obj, pts_l, pts_r, size = [], [], [], [], None
    for fl, fr in zip(left, right):
        gl, gr = read_gray(fl), read_gray(fr)
        if gl.shape != gr.shape:
            raise InputError(f"{fr}: size {gr.shape[1]}x{gr.shape[0]} differs from {fl} ({gl.shape[1]}x{gl.shape[0]})")
        if size is None:
            size = (gl.shape[1], gl.shape[0])
        elif size != (gl.shape[1], gl.shape[0]):
            raise InputError(f"{fl}: image size differs from the first pair's")
        cl, cr = find_corners(gl, board), find_corners(gr, board)
        if cl is None or cr is None:
            log(f"{Path(fl).name if cl is None else Path(fr).name}: {board[0]}x{board[1]} board not found; pair skipped")
            continue
        views.append(Path(fl).name)
        obj.append(objp)
        pts_l.append(cl)
        pts_r.append(cr)
    if len(views) < min_views:
        raise InputError(f"the {board[0]}x{board[1]} board was found in {len(views)} pair(s); at least {min_views} "
                         f"are needed (check the board size: it counts inner corners)")
    rejected: list[str] = []
    while True:
        calib = _calibrate(obj, pts_l, pts_r, size, views, rejected)
        err = calib.per_view_errors.max(axis=1)
        limit = max(max_view_error_px, 3.0 * float(np.median(err)))
        bad = [i for i in np.argsort(-err) if err[i] > limit][:1]  # drop the worst one at a time
        if not bad or len(views) - 1 < min_views:
            from dataclasses import replace

            return replace(calib, epipolar_median_px=float(np.median(epipolar_errors(calib, pts_l, pts_r))))
        i = bad[0]
        log(f"{views[i]}: view reprojection error {err[i]:.2f} px > {limit:.2f} px; rejected")
        rejected.append(views[i])
        for seq in (views, obj, pts_l, pts_r):
            del seq[i]


def _calibrate(obj, pts_l, pts_r, size, views, rejected) -> StereoCalibration:
    rms1, K1, D1, _, _ = cv2.calibrateCamera(obj, pts_l, size, None, None)
    rms2, K2, D2, _, _ = cv2.calibrateCamera(obj, pts_r, size, None, None)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-6)
    R, T = np.eye(3), np.zeros((3, 1))
    # OpenCV 4.6+ also returns per-view rotations and translations before the per-view errors: take the
    # errors from the end so that both signatures work.
    res = cv2.stereoCalibrateExtended(obj, pts_l, pts_r, K1, D1, K2, D2, size, R, T,
                                      flags=cv2.CALIB_FIX_INTRINSIC, criteria=criteria)
    rms, K1, D1, K2, D2, R, T, E, F = res[:9]
    per_view = res[-1]
    return StereoCalibration(K1, D1, K2, D2, R, T, size, E, F, rms=float(rms),
                             per_view_errors=np.asarray(per_view).reshape(-1, 2), views=tuple(views),
                             rejected=tuple(rejected)).rectified()


def epipolar_errors(calib: StereoCalibration, pts_l: list[np.ndarray], pts_r: list[np.ndarray]) -> np.ndarray:
    """|y_left - y_right| (pixels) of corresponding points after rectification."""
    c = calib if calib.R1 is not None else calib.rectified()
    out = []
    for a, b in zip(pts_l, pts_r):
        ra = cv2.undistortPoints(a, c.K1, c.D1, R=c.R1, P=c.P1).reshape(-1, 2)
        rb = cv2.undistortPoints(b, c.K2, c.D2, R=c.R2, P=c.P2).reshape(-1, 2)
        out.append(np.abs(ra[:, 1] - rb[:, 1]))
    return np.concatenate(out) if out else np.zeros(0)


def write_stereo_yaml(path: str | os.PathLike, calib: StereoCalibration) -> None:
    """OpenCV FileStorage YAML with K1 D1 K2 D2 R T E F R1 R2 P1 P2 Q image_width image_height rms (atomic)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.yaml")
    fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", int(calib.image_size[0]))
    fs.write("image_height", int(calib.image_size[1]))
    for name in ("K1", "D1", "K2", "D2", "R", "T", "E", "F", "R1", "R2", "P1", "P2", "Q"):
        value = getattr(calib, name)
        if value is not None:
            fs.write(name, np.asarray(value, dtype=np.float64))
    if calib.rms is not None:
        fs.write("rms", float(calib.rms))
    if calib.per_view_errors is not None:
        fs.write("per_view_errors", np.asarray(calib.per_view_errors, dtype=np.float64))
    fs.release()
    os.replace(tmp, path)


def _matrix_node(node, where: str) -> np.ndarray | None:
    """An ``opencv-matrix`` (rows, cols, data) or ``opencv-nd-matrix`` (sizes, data) node as a float64 array,
    read element by element; None when the node is absent. ``FileNode.mat()`` is not used: on some damaged nodes
    it aborts the whole process instead of raising."""
    if node.empty():
        return None
    if not node.isMap():
        raise InputError(f"{where} is not a matrix")
    sizes, data = node.getNode("sizes"), node.getNode("data")
    if not sizes.empty():
        dims = [sizes.at(i) for i in range(sizes.size())] if sizes.isSeq() else [sizes]
    else:
        dims = [node.getNode("rows"), node.getNode("cols")]
    if data.empty() or not data.isSeq() or not dims or len(dims) > 2 or not all(d.isInt() for d in dims):
        raise InputError(f"{where} is not a matrix (needs integer sizes, or rows and cols, and a data list)")
    shape = tuple(int(d.real()) for d in dims)
    count = int(np.prod(shape))
    if not all(1 <= n <= 64 for n in shape) or data.size() != count:
        raise InputError(f"{where}: a matrix of shape {shape} needs {count} values, got {data.size()}")
    items = [data.at(i) for i in range(count)]
    if not all(item.isReal() or item.isInt() for item in items):
        raise InputError(f"{where}: the matrix holds a value that is not a number")
    return np.array([item.real() for item in items], dtype=np.float64).reshape(shape)  # as FileNode.mat() shapes it


def read_stereo_yaml(path: str | os.PathLike) -> StereoCalibration:
    """Read stereo.yaml; K1, D1, K2, D2, R, T, image_width, image_height are required, the rectification is
    computed when R1, R2, P1, P2, Q are absent."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: stereo calibration not found")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError, UnicodeDecodeError):  # OpenCV's parser fails in several ways on junk
        raise InputError(f"{path}: not an OpenCV FileStorage file") from None
    if not fs.isOpened():
        raise InputError(f"{path}: not an OpenCV FileStorage file")
    try:
        def mat(name: str) -> np.ndarray | None:
            return _matrix_node(fs.getNode(name), f"{path}: {name}")

        values = {name: mat(name) for name in REQUIRED}
        missing = [k for k, v in values.items() if v is None]
        w, h = fs.getNode("image_width"), fs.getNode("image_height")
        if w.empty() or h.empty():
            missing += [k for k, n in (("image_width", w), ("image_height", h)) if n.empty()]
        if missing:
            raise InputError(f"{path}: missing {', '.join(missing)}")
        shapes = {"K1": (3, 3), "K2": (3, 3), "R": (3, 3)}
        for name, shape in shapes.items():
            if values[name].shape != shape:
                raise InputError(f"{path}: {name} must be 3x3, got {values[name].shape}")
        if values["T"].size != 3:
            raise InputError(f"{path}: T must have 3 elements, got {values['T'].size}")
        size = (int(w.real()), int(h.real()))
        rect = {name: mat(name) for name in ("R1", "R2", "P1", "P2", "Q")}
        rms_node = fs.getNode("rms")
        calib = StereoCalibration(values["K1"], values["D1"].ravel(), values["K2"], values["D2"].ravel(), values["R"],
                                  values["T"].reshape(3, 1), size, mat("E"), mat("F"), **rect,
                                  rms=None if rms_node.empty() else float(rms_node.real()),
                                  per_view_errors=mat("per_view_errors"))
    except cv2.error as exc:
        raise InputError(f"{path}: malformed stereo calibration ({exc.err})") from None
    except (SystemError, ValueError, TypeError, AttributeError) as exc:
        raise InputError(f"{path}: malformed stereo calibration ({type(exc).__name__})") from None
    finally:
        fs.release()
    try:
        return calib if all(v is not None for v in rect.values()) else calib.rectified()
    except (cv2.error, ValueError, np.linalg.LinAlgError) as exc:
        raise InputError(f"{path}: the calibration cannot be rectified ({type(exc).__name__})") from None
