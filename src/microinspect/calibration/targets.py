"""Calibration targets: a single ArUco marker or a ChArUco board, and the 3D position of each corner id.

Target frames (M):

* Single marker: origin at the marker centre, x right, y up, z out of the printed face towards the viewer.
  Corner ids 0..3 are OpenCV's ArUco corner order (top-left, top-right, bottom-right, bottom-left), at
  (-s/2, s/2, 0), (s/2, s/2, 0), (s/2, -s/2, 0), (-s/2, -s/2, 0): exactly the order ``SOLVEPNP_IPPE_SQUARE``
  expects.
* ChArUco board: OpenCV's board frame: origin at the board's top-left outer corner, x right, y down the board,
  z into the board (away from a viewer). Corner ids are OpenCV's chessboard-corner ids.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from microinspect.errors import CalibrationError

_DICTIONARIES = {name: getattr(cv2.aruco, name) for name in dir(cv2.aruco) if name.startswith("DICT_")}


def aruco_dictionary(name: str):
    """An OpenCV predefined ArUco dictionary by name (e.g. ``DICT_4X4_50``)."""
    if name not in _DICTIONARIES:
        known = ", ".join(sorted(n for n in _DICTIONARIES if "APRILTAG" not in n)[:12])
        raise CalibrationError(f"unknown ArUco dictionary '{name}'; use one of {known}, ... (OpenCV names)")
    return cv2.aruco.getPredefinedDictionary(_DICTIONARIES[name])


@dataclass(frozen=True)
class MarkerTarget:
    """A single square ArUco marker (defaults: the paper's DICT_4X4_50, id 23, 0.185 m)."""

    dictionary: str = "DICT_4X4_50"
    marker_id: int = 23
    side_m: float = 0.185

    def __post_init__(self):
        if not self.side_m > 0:
            raise CalibrationError(f"marker side must be > 0 m, got {self.side_m}")
        d = aruco_dictionary(self.dictionary)
        if not 0 <= self.marker_id < d.bytesList.shape[0]:
            raise CalibrationError(f"marker id {self.marker_id} is not in {self.dictionary}")

    @property
    def kind(self) -> str:
        return "marker"

    @property
    def is_square_marker(self) -> bool:
        return True

    def corner_points(self) -> np.ndarray:
        """(4, 3) corner positions in M, ids 0..3."""
        h = self.side_m / 2.0
        return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])

    def object_points(self, corner_ids) -> np.ndarray:
        return self.corner_points()[np.asarray(corner_ids, dtype=int)]

    @property
    def extent_m(self) -> tuple[float, float]:
        return (self.side_m, self.side_m)


@dataclass(frozen=True)
class CharucoTarget:
    """A ChArUco board (default about 0.4 x 0.3 m: 5 x 4 squares of 8 cm, markers 6 cm, DICT_4X4_50)."""

    squares_x: int = 5
    squares_y: int = 4
    square_m: float = 0.08
    marker_m: float = 0.06
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self):
        if self.squares_x < 2 or self.squares_y < 2:
            raise CalibrationError("a ChArUco board needs at least 2 x 2 squares")
        if not 0 < self.marker_m < self.square_m:
            raise CalibrationError(f"ChArUco marker size must be in (0, square size), got {self.marker_m}")

    @property
    def kind(self) -> str:
        return "charuco"

    @property
    def is_square_marker(self) -> bool:
        return False

    def board(self):
        """The OpenCV ``CharucoBoard`` for this target."""
        return cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_m, self.marker_m, aruco_dictionary(self.dictionary)
        )

    def corner_points(self) -> np.ndarray:
        """(C, 3) chessboard-corner positions in M, indexed by corner id."""
        return np.asarray(self.board().getChessboardCorners(), dtype=float).reshape(-1, 3)

    def object_points(self, corner_ids) -> np.ndarray:
        return self.corner_points()[np.asarray(corner_ids, dtype=int)]

    @property
    def extent_m(self) -> tuple[float, float]:
        return (self.squares_x * self.square_m, self.squares_y * self.square_m)


Target = MarkerTarget | CharucoTarget
