"""ChArUco calibration boards: definition, detection and the board's pose in one image.

A ChArUco board is a chessboard whose white squares carry ArUco markers: the markers say
which corner is which, so a partly visible or rotated board still gives identified,
sub-pixel chessboard corners. The board frame is OpenCV's: origin at the outer top-left
corner of the printed chessboard, x along the rows, y down the columns, z into the board
(so the printed face is seen from -z).

The default board, 7 x 5 squares of 35 mm with 26 mm 4x4 markers, is 245 x 175 mm: it
fits A4 with margins to hold it by. Print at 100 % and measure a square; pass the measured
size. A larger board (A3, 50 mm squares) helps a camera that sees it from beyond a metre.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from drivers.camera_model import CameraModel

DICTIONARIES: dict[str, int] = {name: getattr(cv2.aruco, name) for name in dir(cv2.aruco) if name.startswith("DICT_")}
MIN_CORNERS = 6  # solvePnP needs 4; more keeps a single view's pose well conditioned


class BoardNotFoundError(ValueError):
    """The board is not (or not enough of it is) visible in an image; the message says why."""


@dataclass(frozen=True)
class BoardSpec:
    """Geometry and marker dictionary of a printed ChArUco board (metres)."""

    squares_x: int = 7
    squares_y: int = 5
    square_m: float = 0.035
    marker_m: float = 0.026
    dictionary: str = "DICT_4X4_50"
    # Boards from OpenCV < 4.6 and from some online generators lay out even row counts differently.
    legacy_pattern: bool = False

    def __post_init__(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise ValueError(f"a ChArUco board needs at least 3 x 3 squares, got {self.squares_x} x {self.squares_y}")
        if not 0.0 < self.marker_m < self.square_m:
            raise ValueError(
                f"marker size {self.marker_m * 1000:.1f} mm must be positive and smaller than the square "
                f"size {self.square_m * 1000:.1f} mm"
            )
        if self.dictionary not in DICTIONARIES:
            options = ", ".join(name for name in DICTIONARIES if "ARUCO" not in name and "APRILTAG" not in name)
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r}; e.g. {options}")
        available = cv2.aruco.getPredefinedDictionary(DICTIONARIES[self.dictionary]).bytesList.shape[0]
        needed = self.marker_count
        if needed > available:
            raise ValueError(
                f"a {self.squares_x} x {self.squares_y} board needs {needed} markers but {self.dictionary} has "
                f"{available}; choose a larger dictionary"
            )

    @cached_property
    def board(self) -> cv2.aruco.CharucoBoard:
        dictionary = cv2.aruco.getPredefinedDictionary(DICTIONARIES[self.dictionary])
        board = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m, dictionary)
        board.setLegacyPattern(self.legacy_pattern)
        return board

    @cached_property
    def detector(self) -> cv2.aruco.CharucoDetector:
        return cv2.aruco.CharucoDetector(self.board)

    @property
    def size_m(self) -> tuple[float, float]:
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    @property
    def center(self) -> np.ndarray:
        """The middle of the chessboard in the board frame."""
        width, height = self.size_m
        return np.array([width / 2, height / 2, 0.0])

    @property
    def corner_count(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    @property
    def marker_count(self) -> int:
        return self.squares_x * self.squares_y // 2

    @property
    def corners(self) -> np.ndarray:
        """Board-frame positions (N x 3) of the inner chessboard corners, indexed by corner id."""
        return np.asarray(self.board.getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    def describe(self) -> str:
        return (
            f"{self.squares_x} x {self.squares_y} squares of {self.square_m * 1000:g} mm, "
            f"{self.marker_m * 1000:g} mm {self.dictionary} markers"
        )

    def image(self, pixels_per_square: int, margin_px: int = 0) -> np.ndarray:
        """The printable board, grey uint8, with a white margin of `margin_px` around the squares.

        Texel (i, j) covers board-frame [j, j+1) x [i, i+1) * square_m / pixels_per_square,
        offset by the margin, so a texture maps back to the board frame exactly.
        """
        if pixels_per_square < 1 or margin_px < 0:
            raise ValueError(f"pixels_per_square must be >= 1 and margin_px >= 0, got {pixels_per_square}, {margin_px}")
        size = (self.squares_x * pixels_per_square + 2 * margin_px, self.squares_y * pixels_per_square + 2 * margin_px)
        return self.board.generateImage(size, marginSize=margin_px, borderBits=1)


def write_printable(path: str | Path, spec: BoardSpec, dpi: int = 300) -> tuple[float, float]:
    """Save the board as a PNG that prints at its true size (the DPI is stored in the file)
    with a quarter-square white margin; returns the printed size in mm."""
    from PIL import Image

    pixels_per_square = int(round(spec.square_m / 0.0254 * dpi))
    image = spec.image(pixels_per_square, margin_px=pixels_per_square // 4)
    Image.fromarray(image).save(path, dpi=(dpi, dpi))
    height, width = image.shape
    return width / dpi * 25.4, height / dpi * 25.4


@dataclass(frozen=True)
class BoardObservation:
    """The board seen in one image: its corners and its pose in the camera's optical frame."""

    corner_ids: np.ndarray  # (N,) int, indices into BoardSpec.corners
    image_points: np.ndarray  # (N, 2) pixels
    marker_count: int
    T_camera_board: np.ndarray  # 4x4, metres
    reprojection_rms_px: float

    @property
    def corner_count(self) -> int:
        return len(self.corner_ids)


def detect_corners(image: np.ndarray, spec: BoardSpec, min_corners: int = MIN_CORNERS) -> tuple[np.ndarray, np.ndarray, int]:
    """(corner ids, pixels N x 2, markers seen) of the board in an RGB or grey image.

    Raises BoardNotFoundError saying what was missing: no markers, markers but no corners
    (the board definition does not match the print), too few corners, or corners on a line.
    """
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    corners, ids, _, marker_ids = spec.detector.detectBoard(grey)
    markers = 0 if marker_ids is None else len(marker_ids)
    if markers == 0:
        raise BoardNotFoundError(
            f"no {spec.dictionary} markers in the image: is the whole board in view, lit and in focus?"
        )
    seen = 0 if ids is None else len(ids)
    if seen == 0:
        if markers < max(4, spec.marker_count // 2):
            raise BoardNotFoundError(
                f"only {markers} markers and no chessboard corners seen: bring more of the board into view"
            )
        raise BoardNotFoundError(
            f"{markers} markers found but no chessboard corners: check that the board is {spec.describe()}"
            + ("" if spec.legacy_pattern else " (a board printed by an older generator may need the legacy pattern)")
        )
    if seen < min_corners:
        raise BoardNotFoundError(
            f"only {seen} of {spec.corner_count} corners seen (need {min_corners}): bring more of the board into view"
        )
    ids = ids.reshape(-1).astype(np.int64)
    if spec.board.checkCharucoCornersCollinear(ids.astype(np.int32)):
        raise BoardNotFoundError(f"the {seen} corners seen lie on one line: bring more of the board into view")
    return ids, corners.reshape(-1, 2).astype(np.float64), markers


def board_pose(
    corner_ids: np.ndarray, image_points: np.ndarray, spec: BoardSpec, model: CameraModel
) -> tuple[np.ndarray, float]:
    """(T_camera_board, reprojection RMS in px) from identified corners, by iterative PnP
    (IPPE for the planar start, then Levenberg-Marquardt on the reprojection error)."""
    object_points = spec.corners[corner_ids]
    ok, rvec, tvec = cv2.solvePnP(
        object_points, image_points, model.camera_matrix, model.dist_coeffs, flags=cv2.SOLVEPNP_IPPE
    )
    if not ok:
        raise BoardNotFoundError(f"no board pose fits the {len(corner_ids)} corners seen")
    rvec, tvec = cv2.solvePnPRefineLM(object_points, image_points, model.camera_matrix, model.dist_coeffs, rvec, tvec)
    projected, _ = cv2.projectPoints(object_points, rvec, tvec, model.camera_matrix, model.dist_coeffs)
    rms = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - image_points) ** 2, axis=1))))
    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(rvec)[0]
    pose[:3, 3] = tvec.reshape(3)
    return pose, rms


def observe_board(
    image: np.ndarray, spec: BoardSpec, model: CameraModel, min_corners: int = MIN_CORNERS
) -> BoardObservation:
    """Detect the board in an image and estimate its pose with the camera's intrinsics."""
    ids, points, markers = detect_corners(image, spec, min_corners)
    T_camera_board, rms = board_pose(ids, points, spec, model)
    return BoardObservation(ids, points, markers, T_camera_board, rms)
