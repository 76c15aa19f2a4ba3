"""The dashboard video of a localization run (`kr-locate --dashboard OUT.mp4`): what the camera
saw and what was concluded from it, one video frame per flight frame.

Each video frame has three panels: the flight frame with its detections and the cars the pose
was fitted to (inliers green, outliers red); the map (the reference map, or a plain canvas) with
the dictionary's identities, the track so far, the truth, the camera's footprint and this frame's
matched identities; and a strip of the error against truth, the filter's sigma and the lock
state over the last `strip_s` seconds.

Frames are written as they come, so memory stays bounded on any flight: the map with the track
drawn so far is one image, drawn onto segment by segment; the strip keeps `strip_s` seconds of
numbers. Everything is drawn with OpenCV (no figure library): a frame costs milliseconds.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from .errors import InputError
from .geo import LocalFrame, ReferenceMap, ground_distance_m

if TYPE_CHECKING:
    from .flight import TruthRow
    from .localization.loop import FrameResult

CODECS = {".mp4": "mp4v", ".avi": "MJPG"}
"""What the installed opencv-python-headless writes and reads back, by file extension."""

# BGR, as OpenCV draws
STATUS_BGR = {"lock": (44, 160, 44), "coast": (14, 127, 255), "nofix": (127, 127, 127)}
INLIER_BGR, OUTLIER_BGR, DETECTION_BGR = (60, 220, 60), (40, 40, 230), (235, 235, 235)
FOOTPRINT_BGR, TRUTH_BGR, SIGMA_BGR, ERROR_BGR = (255, 255, 0), (255, 160, 40), (255, 255, 0), (255, 255, 255)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def video_codec(path: str | Path) -> str:
    """The FourCC for a dashboard file, or one line saying which extensions are written."""
    codec = CODECS.get(Path(path).suffix.lower())
    if codec is None:
        raise InputError(f"{path}: a dashboard video must end in {' or '.join(CODECS)} "
                         f"({', '.join(f'{k} as {v}' for k, v in CODECS.items())}); choose another name")
    return codec


@dataclass(frozen=True)
class DashboardConfig:
    """Sizes of the video: `width` px in all (frame and map side by side, the strip below),
    the strip's height, the seconds of history it shows and the least metres its scale reaches
    (it grows in round steps to hold the largest value shown); `margin_m` around what the map
    panel shows."""

    width: int = 1280
    strip_height: int = 160
    strip_s: float = 60.0
    strip_min_m: float = 1.0
    margin_m: float = 30.0

    def __post_init__(self) -> None:
        if self.width < 320 or self.strip_height < 60 or self.strip_s <= 0 or self.strip_min_m <= 0:
            raise InputError(f"dashboard: width >= 320 px, strip height >= 60 px and positive spans needed, got {self}")


class MapPanel:
    """The map panel: local metres (north up) → panel pixels, over a background of the map
    (warped once) or a plain canvas, on which the track is drawn as it grows."""

    def __init__(self, size: tuple[int, int], frame: LocalFrame, extent_en: np.ndarray, margin_m: float,
                 ref_map: ReferenceMap | None = None, identities_en: np.ndarray | None = None) -> None:
        self.width, self.height = size
        lo, hi = extent_en.min(axis=0) - margin_m, extent_en.max(axis=0) + margin_m
        self.scale = min(self.width / (hi[0] - lo[0]), self.height / (hi[1] - lo[1]))   # px per metre
        self.centre = (lo + hi) / 2
        self.trail = _map_background(self, frame, ref_map) if ref_map is not None else \
            np.full((self.height, self.width, 3), 48, np.uint8)
        _scale_bar(self.trail, self.scale)
        for x, y in self.to_px(identities_en if identities_en is not None else np.empty((0, 2))):
            cv2.rectangle(self.trail, (x - 2, y - 2), (x + 2, y + 2), (255, 255, 255), -1)
            cv2.rectangle(self.trail, (x - 2, y - 2), (x + 2, y + 2), (0, 0, 0), 1)

    def to_px(self, en: np.ndarray) -> np.ndarray:
        """Panel pixels (N, 2 int) of local points (N, 2)."""
        en = np.asarray(en, float).reshape(-1, 2)
        x = self.width / 2 + (en[:, 0] - self.centre[0]) * self.scale
        y = self.height / 2 - (en[:, 1] - self.centre[1]) * self.scale
        return np.round(np.column_stack([x, y])).astype(np.int32)

    def extend(self, a: np.ndarray | None, b: np.ndarray | None, colour: tuple[int, int, int], thick: int) -> None:
        """Draw one segment of a path onto the trail for good (a gap where either end is missing)."""
        if a is not None and b is not None:
            cv2.line(self.trail, *map(tuple, self.to_px(np.array([a, b]))), colour, thick, cv2.LINE_AA)


def _map_background(panel: MapPanel, frame: LocalFrame, ref_map: ReferenceMap) -> np.ndarray:
    """The reference map under the panel, north up: three panel corners through lat/lon to map
    pixels give the affine (a few hundred metres are flat); the map is read only where it shows,
    area-averaged first where it is much finer than the panel."""
    w, h = panel.width, panel.height
    corners = np.array([[0, 0], [w, 0], [0, h], [w, h]], float)
    en = np.column_stack([panel.centre[0] + (corners[:, 0] - w / 2) / panel.scale,
                          panel.centre[1] - (corners[:, 1] - h / 2) / panel.scale])
    uv = np.column_stack(ref_map.latlon_to_pixel(*frame.to_latlon(en[:, 0], en[:, 1])))
    u0, v0 = np.clip(np.floor(uv.min(axis=0)), 0, [ref_map.width, ref_map.height])
    u1, v1 = np.clip(np.ceil(uv.max(axis=0)), 0, [ref_map.width, ref_map.height])
    crop = ref_map.read_window(u0, v0, u1, v1)
    if crop.size == 0:
        return np.full((h, w, 3), 48, np.uint8)
    shrink = max(1.0, (u1 - u0) / w, (v1 - v0) / h)
    if shrink > 1.5:
        crop = cv2.resize(crop, (max(1, round(crop.shape[1] / shrink)), max(1, round(crop.shape[0] / shrink))),
                          interpolation=cv2.INTER_AREA)
    sx, sy = crop.shape[1] / max(u1 - u0, 1), crop.shape[0] / max(v1 - v0, 1)
    src = np.float32(corners[:3])
    dst = np.float32(np.column_stack([(uv[:3, 0] - u0) * sx, (uv[:3, 1] - v0) * sy]))
    warped = cv2.warpAffine(cv2.cvtColor(crop, cv2.COLOR_RGB2BGR), cv2.getAffineTransform(src, dst), (w, h),
                            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderValue=(48, 48, 48))
    return (warped * 0.8).astype(np.uint8)   # dimmed, so that the drawing on it stands out


def _scale_bar(image: np.ndarray, px_per_m: float) -> None:
    """A bar of a round number of metres, bottom left."""
    metres = next((m for m in (5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000) if m * px_per_m >= 60), 10000)
    x0, y0 = 10, image.shape[0] - 12
    x1 = x0 + round(metres * px_per_m)
    cv2.line(image, (x0, y0), (x1, y0), (255, 255, 255), 3)
    cv2.putText(image, f"{metres} m", (x0, y0 - 6), _FONT, 0.45, (255, 255, 255), 1, cv2.LINE_AA)


@dataclass(frozen=True)
class _Sample:
    time_s: float
    error_m: float | None
    sigma_m: float | None
    status: str


class Strip:
    """Error, sigma and lock state over the last `strip_s` seconds (a bounded history)."""

    def __init__(self, size: tuple[int, int], config: DashboardConfig) -> None:
        self.width, self.height, self.config = *size, config
        self.samples: deque[_Sample] = deque()

    def add(self, sample: _Sample) -> None:
        self.samples.append(sample)
        while sample.time_s - self.samples[0].time_s > self.config.strip_s:
            self.samples.popleft()

    def draw(self) -> np.ndarray:
        cfg, w, h = self.config, self.width, self.height
        out = np.full((h, w, 3), 24, np.uint8)
        band, left, top = 14, 44, 8
        plot_h = h - band - top - 20   # room below for the times
        end = max(self.samples[-1].time_s, self.samples[0].time_s + cfg.strip_s) if self.samples else cfg.strip_s
        times = np.array([s.time_s for s in self.samples])
        x = np.round(left + (times - (end - cfg.strip_s)) / cfg.strip_s * (w - left - 8)).astype(np.int32)
        shown = [v for s in self.samples for v in (s.error_m, s.sigma_m) if v is not None and math.isfinite(v)]
        top_m = _round_up(max([cfg.strip_min_m, *shown]))

        def y_of(metres: float) -> int:
            return round(top + plot_h * (1.0 - metres / top_m))

        for metres in np.linspace(0.0, top_m, 3):
            y = y_of(metres)
            cv2.line(out, (left, y), (w - 8, y), (70, 70, 70), 1)
            cv2.putText(out, f"{metres:g} m", (4, y + 4), _FONT, 0.38, (200, 200, 200), 1, cv2.LINE_AA)
        for t, anchor in ((end - cfg.strip_s, left), (end, w - 8)):
            label = f"{max(t, 0.0):.0f} s"
            width = cv2.getTextSize(label, _FONT, 0.38, 1)[0][0]
            cv2.putText(out, label, (anchor - (width if anchor > left else 0), top + plot_h + 14), _FONT, 0.38,
                        (200, 200, 200), 1, cv2.LINE_AA)
        for i, s in enumerate(self.samples):   # each sample owns the time up to the next one
            x1 = x[i + 1] if i + 1 < len(x) else x[i] + 2
            cv2.rectangle(out, (int(x[i]), h - band - 2), (int(max(x1 - 1, x[i])), h - 3), STATUS_BGR[s.status], -1)
        for name, colour in (("sigma_m", SIGMA_BGR), ("error_m", ERROR_BGR)):
            run: list[tuple[int, int]] = []
            for xi, s in zip(x, self.samples):
                value = getattr(s, name)
                if value is None or not math.isfinite(value):
                    _polyline(out, run, colour)
                    run = []
                else:
                    run.append((int(xi), y_of(value)))
            _polyline(out, run, colour)
        legend = [("error", ERROR_BGR), ("sigma", SIGMA_BGR), *STATUS_BGR.items()]
        x0 = w - 8 - 80 * len(legend)
        for i, (label, colour) in enumerate(legend):
            cv2.rectangle(out, (x0 + 80 * i, 6), (x0 + 80 * i + 10, 16), colour, -1)
            cv2.putText(out, label, (x0 + 80 * i + 14, 16), _FONT, 0.4, (220, 220, 220), 1, cv2.LINE_AA)
        return out


def _round_up(metres: float) -> float:
    """The smallest of 1, 2, 5 × a power of ten that is at least `metres`."""
    power = 10.0 ** math.floor(math.log10(metres))
    return next(step * power for step in (1, 2, 5, 10) if step * power >= metres)


def _polyline(image: np.ndarray, points: list[tuple[int, int]], colour: tuple[int, int, int]) -> None:
    if len(points) == 1:
        cv2.circle(image, points[0], 2, colour, -1)
    elif points:
        cv2.polylines(image, [np.array(points, np.int32)], False, colour, 1, cv2.LINE_AA)


class Dashboard:
    """Writes the dashboard video frame by frame (`write`); a context manager that releases the
    writer. `path` is where the video goes (the caller stages it: see `keyregion.fileio`),
    `camera_size` the flight frames' (width, height), `frame` the local frame of the fixes."""

    def __init__(self, path: str | Path, camera_size: tuple[int, int], frame: LocalFrame, fps: float,
                 ref_map: ReferenceMap | None = None, identities_latlon: np.ndarray | None = None,
                 truth: Sequence[TruthRow] | None = None, config: DashboardConfig = DashboardConfig()) -> None:
        codec = video_codec(path)
        self.config, self.frame = config, frame
        half = config.width // 2
        self.panel = (half, 2 * round(half * camera_size[1] / camera_size[0] / 2))
        self.size = (2 * half, self.panel[1] + config.strip_height + config.strip_height % 2)
        ids = np.asarray(identities_latlon if identities_latlon is not None else np.empty((0, 2)), float).reshape(-1, 2)
        ids_en = np.column_stack(frame.to_enu(ids[:, 0], ids[:, 1])) if len(ids) else np.empty((0, 2))
        self.truth_latlon = {row.frame: (row.lat, row.lon) for row in truth or ()}
        truth_en = np.column_stack(frame.to_enu(*np.array(list(self.truth_latlon.values())).T)) \
            if self.truth_latlon else np.empty((0, 2))
        self.truth_en = dict(zip(self.truth_latlon, map(tuple, truth_en)))
        self.map = MapPanel(self.panel, frame, _extent(ids_en, truth_en, frame, ref_map), config.margin_m, ref_map,
                            ids_en)
        self.strip = Strip((self.size[0], self.size[1] - self.panel[1]), config)
        self.last_en: np.ndarray | None = None
        self.last_truth: tuple[float, float] | None = None
        self.frames = 0
        self.writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), float(fps), self.size)
        if not self.writer.isOpened():
            raise OSError(f"{path}: OpenCV could not open a {codec} video writer")

    def __enter__(self) -> Dashboard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.writer.release()

    def write(self, result: FrameResult) -> None:
        """Draw one frame's result and append it to the video (needs `result.image`)."""
        if result.image is None:
            raise ValueError("the dashboard draws the frame: pass the FrameResult with its image")
        point = result.point
        en = np.array(self.frame.to_enu(point.lat, point.lon), float) if point.has_position else None
        truth = self.truth_latlon.get(point.frame)
        error = float(ground_distance_m(point.lat, point.lon, *truth)) if en is not None and truth else None
        self.map.extend(self.last_truth, self.truth_en.get(point.frame), TRUTH_BGR, 1)
        self.map.extend(self.last_en, en, STATUS_BGR[point.status], 2)
        self.last_en, self.last_truth = en, self.truth_en.get(point.frame)
        self.strip.add(_Sample(point.time_s, error, point.sigma_m, point.status))
        top = np.hstack([self._frame_panel(result, error), self._map_panel(result, en)])
        self.writer.write(np.vstack([top, self.strip.draw()]))
        self.frames += 1

    def _frame_panel(self, result: FrameResult, error: float | None) -> np.ndarray:
        image = result.image
        sx, sy = self.panel[0] / image.shape[1], self.panel[1] / image.shape[0]
        out = cv2.cvtColor(cv2.resize(image, self.panel, interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2BGR)
        for det in result.detections:
            x1, y1, x2, y2 = det.bbox
            cv2.rectangle(out, (round(x1 * sx), round(y1 * sy)), (round(x2 * sx), round(y2 * sy)), DETECTION_BGR, 1)
        for m in result.fix.pose_matches:
            centre = (round(m.uv[0] * sx), round(m.uv[1] * sy))
            cv2.circle(out, centre, 6, INLIER_BGR if m.inlier else OUTLIER_BGR, 2, cv2.LINE_AA)
        point, fix = result.point, result.fix
        text = [f"frame {point.frame}  t {point.time_s:.1f} s  {point.status.upper()}",
                f"{fix.model or fix.reason or 'no fix'}: {len(result.detections)} cars, {fix.matches} matches, "
                f"{fix.inliers} inliers"]
        if point.sigma_m is not None or error is not None:
            text.append("  ".join(([f"sigma {point.sigma_m:.2f} m"] if point.sigma_m is not None else [])
                                  + ([f"error {error:.2f} m"] if error is not None else [])))
        _caption(out, text, STATUS_BGR[point.status])
        return out

    def _map_panel(self, result: FrameResult, en: np.ndarray | None) -> np.ndarray:
        out = self.map.trail.copy()
        fix = result.fix
        if fix.footprint_en:
            cv2.polylines(out, [self.map.to_px(np.array(fix.footprint_en))], True, FOOTPRINT_BGR, 1, cv2.LINE_AA)
        for m in fix.pose_matches:
            (x, y), = self.map.to_px(np.array(m.ground_en))
            cv2.circle(out, (int(x), int(y)), 4, INLIER_BGR if m.inlier else OUTLIER_BGR, 1, cv2.LINE_AA)
        if en is not None:
            (x, y), = self.map.to_px(en)
            point = result.point
            if point.sigma_m is not None and math.isfinite(point.sigma_m):
                radius = max(3, round(2 * point.sigma_m * self.map.scale))   # 2 sigma
                cv2.circle(out, (int(x), int(y)), min(radius, 4 * self.map.width), SIGMA_BGR, 1, cv2.LINE_AA)
            cv2.circle(out, (int(x), int(y)), 4, STATUS_BGR[point.status], -1, cv2.LINE_AA)
        _caption(out, ["map: identities (squares), track by status, truth (blue), footprint, 2-sigma circle"],
                 (200, 200, 200))
        return out


def _caption(image: np.ndarray, lines: Sequence[str], colour: tuple[int, int, int]) -> None:
    """Lines of text on a dark band at the top of a panel."""
    band = 8 + 17 * len(lines)
    image[:band] = (image[:band] * 0.35).astype(np.uint8)
    for i, line in enumerate(lines):
        cv2.putText(image, line, (8, 18 + 17 * i), _FONT, 0.48, colour if i == 0 else (235, 235, 235), 1,
                    cv2.LINE_AA)


def _extent(identities_en: np.ndarray, truth_en: np.ndarray, frame: LocalFrame,
            ref_map: ReferenceMap | None) -> np.ndarray:
    """The points (local metres) the map panel must show: the identities and the truth where
    there are any, else the whole reference map, else 100 m around the frame's origin."""
    points = np.vstack([identities_en, truth_en])
    if len(points):
        return points
    if ref_map is not None:
        u = np.array([0.0, ref_map.width, 0.0, ref_map.width])
        v = np.array([0.0, 0.0, ref_map.height, ref_map.height])
        return np.column_stack(frame.to_enu(*ref_map.pixel_to_latlon(u, v)))
    return np.array([[-100.0, -100.0], [100.0, 100.0]])
