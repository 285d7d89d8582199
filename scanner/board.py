"""The calibration target's definition (a ChArUco board), shared by the calibration tools and
the simulator that renders it.

Board frame: origin at the board's top-left outer corner, x along the squares' columns, y down
the rows, z into the board (right-handed, OpenCV's convention), millimetres.  ChArUco corner
``i`` is inner chessboard corner ``i`` of ``cv2.aruco.CharucoBoard.getChessboardCorners()``.
Boards printed with OpenCV older than 4.6 and an even number of rows use the legacy layout
(:attr:`BoardSpec.legacy`, ``setLegacyPattern(True)``).  Detection lives in
:mod:`calibration.charuco`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import cv2
import numpy as np

from scanner.errors import ParameterError

__all__ = ["DEFAULT_BOARD", "BoardSpec"]


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: ``squares_x`` x ``squares_y`` squares of ``square_mm``, markers of
    ``marker_mm`` from the predefined ArUco dictionary ``dictionary`` (``cv2.aruco`` name)."""

    squares_x: int = 12
    squares_y: int = 9
    square_mm: float = 24.0
    marker_mm: float = 15.0
    dictionary: str = "DICT_5X5_100"
    legacy: bool = False

    def __post_init__(self) -> None:
        if not (3 <= self.squares_x <= 64 and 3 <= self.squares_y <= 64):
            raise ParameterError(f"board of {self.squares_x}x{self.squares_y} squares is out of range")
        if not (0 < self.marker_mm < self.square_mm):
            raise ParameterError(
                f"marker size {self.marker_mm} mm must be positive and below the square size "
                f"{self.square_mm} mm"
            )
        if not hasattr(cv2.aruco, self.dictionary):
            raise ParameterError(f"unknown ArUco dictionary {self.dictionary!r}")

    @property
    def size_mm(self) -> tuple[float, float]:
        """(width, height) of the squares' area in mm."""
        return self.squares_x * self.square_mm, self.squares_y * self.square_mm

    @property
    def n_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    def board(self) -> Any:
        """A new ``cv2.aruco.CharucoBoard`` for this spec."""
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        b = cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), float(self.square_mm), float(self.marker_mm), d
        )
        if self.legacy:
            b.setLegacyPattern(True)
        n_markers = (self.squares_x * self.squares_y) // 2
        if n_markers > d.bytesList.shape[0]:
            raise ParameterError(
                f"board needs {n_markers} markers but {self.dictionary} holds {d.bytesList.shape[0]}"
            )
        return b

    def object_points(self) -> np.ndarray:
        """(n_corners, 3) float64 corner positions in the board frame, mm (index = corner id)."""
        return np.asarray(self.board().getChessboardCorners(), np.float64).reshape(-1, 3)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BoardSpec:
        try:
            return cls(
                int(d["squares_x"]),
                int(d["squares_y"]),
                float(d["square_mm"]),
                float(d["marker_mm"]),
                str(d.get("dictionary", "DICT_5X5_100")),
                bool(d.get("legacy", False)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ParameterError(f"board definition {d!r} is incomplete or malformed ({exc})") from exc

    def texture(self, px_per_mm: float, margin_mm: float = 10.0) -> tuple[np.ndarray, float]:
        """The printed board as reflectance-ready image (uint8, 255 = white) with a white
        margin of ``margin_mm``; returns (image, margin_mm).  Pixel (i, j) covers board
        coordinates ``((j + 0.5) / px_per_mm - margin_mm, (i + 0.5) / px_per_mm - margin_mm)``."""
        w_mm, h_mm = self.size_mm
        wpx, hpx = round(w_mm * px_per_mm), round(h_mm * px_per_mm)
        img = self.board().generateImage((wpx, hpx), marginSize=0, borderBits=1)
        m = round(margin_mm * px_per_mm)
        return cv2.copyMakeBorder(img, m, m, m, m, cv2.BORDER_CONSTANT, value=255), m / px_per_mm


DEFAULT_BOARD = BoardSpec()
