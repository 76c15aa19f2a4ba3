"""Pictures people look at: detections on a frame, identities on the map, and the localization
track and its error over time (PNG figures drawn off-screen with matplotlib's Agg canvas).

A simulated flight's path picture is drawn by the simulator itself (`keyregion.sim.fly`), which
sits below this layer."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from .fileio import atomic_path
from .tracks import TrackPoint, track_summary

if TYPE_CHECKING:
    from .detection.sliced import Detection
    from .dictionary import IdentityDictionary
    from .flight import TruthRow
    from .geo import ReferenceMap

DETECTION_COLOUR = (255, 64, 32)   # RGB
TRUTH_COLOUR = (40, 220, 255)


def draw_detections(image_rgb: np.ndarray, detections: Sequence[Detection],
                    truth: Sequence[Sequence[float]] = ()) -> np.ndarray:
    """A copy of the image with detections (scored boxes) and optional ground-truth boxes."""
    out = image_rgb.copy()
    thick = max(1, round(min(out.shape[:2]) / 500))
    for box in truth:
        x1, y1, x2, y2 = (int(round(v)) for v in box)
        cv2.rectangle(out, (x1, y1), (x2, y2), TRUTH_COLOUR, thick)
    for det in detections:
        x1, y1, x2, y2 = (int(round(v)) for v in det.bbox)
        cv2.rectangle(out, (x1, y1), (x2, y2), DETECTION_COLOUR, thick)
        cv2.putText(out, f"{det.score:.2f}", (x1, max(10, y1 - 3)), cv2.FONT_HERSHEY_SIMPLEX, 0.35 * thick,
                    DETECTION_COLOUR, 1, cv2.LINE_AA)
    return out


def save_png(path: str | Path, image_rgb: np.ndarray) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")


STATUS_COLOURS = {"lock": "#2ca02c", "coast": "#ff7f0e", "nofix": "#7f7f7f"}
"""One colour per track status, shared by the track and error figures."""
_TRUTH_LINE = "#1f77b4"


def save_figure(path: str | Path, fig: Figure) -> Path:
    """Draw `fig` off-screen and write it as a PNG, atomically."""
    FigureCanvasAgg(fig)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    return Path(path)


def _broken(points: Sequence[TrackPoint], x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x, y of the positioned points with NaN inserted at nofix gaps, so the line breaks there."""
    xs, ys, j, gap = [], [], 0, False
    for p in points:
        if not p.has_position:
            gap = True
            continue
        if gap and xs:
            xs.append(np.nan)
            ys.append(np.nan)
        xs.append(x[j])
        ys.append(y[j])
        j, gap = j + 1, False
    return np.asarray(xs, float), np.asarray(ys, float)


def plot_track(path: str | Path, points: Sequence[TrackPoint], truth_rows: Sequence[TruthRow] | None = None,
               ref_map: ReferenceMap | None = None,
               identities_latlon: Sequence[tuple[float, float]] | None = None) -> Path:
    """The estimated track coloured by status, with truth and key-regions, as a PNG (paper Fig. 9).

    Over `ref_map` (cropped to the plotted content, read window-wise so big GeoTIFFs need not fit
    in memory) or, without a map, on longitude/latitude axes with a 1:1 ground aspect.
    """
    positioned = [p for p in points if p.has_position]
    lat = np.array([p.lat for p in positioned], float)
    lon = np.array([p.lon for p in positioned], float)
    truth_lat = np.array([r.lat for r in truth_rows or ()], float)
    truth_lon = np.array([r.lon for r in truth_rows or ()], float)
    ids = np.asarray(identities_latlon if identities_latlon is not None else np.empty((0, 2)), float).reshape(-1, 2)

    def xy(la: np.ndarray, lo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if ref_map is None or la.size == 0:
            return lo, la
        return ref_map.latlon_to_pixel(la, lo)

    (x, y), (tx, ty), (ix, iy) = xy(lat, lon), xy(truth_lat, truth_lon), xy(ids[:, 0], ids[:, 1])
    all_x, all_y = np.concatenate([x, tx, ix]), np.concatenate([y, ty, iy])
    if ref_map is not None:
        if all_x.size:
            margin = max(20.0, 0.1 * max(np.ptp(all_x), np.ptp(all_y)))
            u0, u1 = max(0.0, all_x.min() - margin), min(ref_map.width, all_x.max() + margin)
            v0, v1 = max(0.0, all_y.min() - margin), min(ref_map.height, all_y.max() + margin)
        else:
            u0, v0, u1, v1 = 0.0, 0.0, ref_map.width, ref_map.height
        u0, v0, u1, v1 = np.floor(u0), np.floor(v0), np.ceil(u1), np.ceil(v1)
        ground_aspect = (v1 - v0) / max(u1 - u0, 1.0)
    else:
        mid_lat = float(np.mean(all_y)) if all_y.size else 0.0
        stretch = 1.0 / math.cos(math.radians(mid_lat))
        ground_aspect = stretch * np.ptp(all_y) / np.ptp(all_x) if all_x.size and np.ptp(all_x) > 0 else 1.0
    # a figure shaped like the area, so a long flight line is not a thin strip in a square
    fig = Figure(figsize=(9.0, float(np.clip(8.0 * ground_aspect, 3.5, 9.0)) + 1.2), layout="constrained")
    ax = fig.add_subplot()
    _backdrop(ax, ref_map, (u0, v0, u1, v1) if ref_map is not None else None, 1.0 if ref_map is not None else stretch)
    if ix.size:
        ax.scatter(ix, iy, marker="s", s=18, facecolor="white", edgecolor="black", linewidth=0.6,
                   label=f"key-regions ({ix.size})", zorder=2)
    if tx.size:
        ax.plot(tx, ty, color=_TRUTH_LINE, linewidth=2.0, label="truth", zorder=3)
    if x.size:
        ax.plot(*_broken(points, x, y), color="black", linewidth=0.8, alpha=0.7, zorder=4)
        status = np.array([p.status for p in positioned])
        for name in ("lock", "coast"):
            sel = status == name
            if sel.any():
                ax.scatter(x[sel], y[sel], s=14, color=STATUS_COLOURS[name], edgecolor="black", linewidth=0.3,
                           label=f"{name} ({int(sel.sum())})", zorder=5)
    summary = track_summary(points)
    if summary["nofix_frames"]:
        ax.plot([], [], " ", label=f"nofix ({summary['nofix_frames']}, no position)")
    title = f"Estimated track: {summary['frames']} frames, lock rate {100 * summary['lock_rate']:.1f} %"
    if "mean_error_m" in summary:
        title += f", mean error {summary['mean_error_m']:.2f} m"
    ax.set_title(title)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize="small", framealpha=0.85)
    return save_figure(path, fig)


def _status_spans(times: np.ndarray, statuses: Sequence[str]) -> list[tuple[float, float, str]]:
    """(start, end, status) runs, each frame owning the time halfway to its neighbours."""
    if times.size == 0:
        return []
    gaps = np.diff(times)
    half = gaps[0] / 2.0 if gaps.size else 0.5
    edges = np.concatenate([[times[0] - half], (times[:-1] + times[1:]) / 2.0,
                            [times[-1] + (gaps[-1] / 2.0 if gaps.size else 0.5)]])
    spans: list[tuple[float, float, str]] = []
    for i, status in enumerate(statuses):
        if spans and spans[-1][2] == status:
            spans[-1] = (spans[-1][0], edges[i + 1], status)
        else:
            spans.append((edges[i], edges[i + 1], status))
    return spans


def plot_errors(path: str | Path, points: Sequence[TrackPoint]) -> Path:
    """Horizontal error over time with lock/coast/nofix shading, mean and median, as a PNG (paper
    Fig. 10). The filter's own 1-sigma is drawn too: an honest filter's error stays near it."""
    times = np.array([p.time_s for p in points], float)
    errors = np.array([np.nan if p.error_m is None else p.error_m for p in points], float)
    sigmas = np.array([np.nan if p.sigma_m is None else p.sigma_m for p in points], float)
    fig = Figure(figsize=(10, 4.5), layout="constrained")
    ax = fig.add_subplot()
    for start, end, status in _status_spans(times, [p.status for p in points]):
        ax.axvspan(start, end, color=STATUS_COLOURS[status], alpha=0.15, linewidth=0)
    handles = [Patch(color=STATUS_COLOURS[s], alpha=0.3, label=s) for s in ("lock", "coast", "nofix")]
    ax.plot(times, errors, color="black", linewidth=1.2, marker=".", markersize=3, label="error")
    if np.isfinite(sigmas).any():
        ax.plot(times, sigmas, color="#9467bd", linestyle="--", linewidth=1.0, label="filter 1-sigma")
    summary = track_summary(points)
    if "mean_error_m" in summary:
        ax.axhline(summary["mean_error_m"], color="#d62728", linewidth=1.0,
                   label=f"mean {summary['mean_error_m']:.2f} m")
        ax.axhline(summary["median_error_m"], color="#d62728", linestyle=":", linewidth=1.2,
                   label=f"median {summary['median_error_m']:.2f} m")
    else:
        positioned = any(p.lat is not None for p in points)
        why = "no error_m in this track (localize with truth to get errors)" if positioned else \
            "no frame has a position (no fix, no coasting): no error to show"
        ax.text(0.5, 0.5, why, transform=ax.transAxes,
                ha="center", va="center", color="#555555")
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("horizontal error (m)")
    ax.set_title(f"Localization error: {summary['frames']} frames, lock rate {100 * summary['lock_rate']:.1f} %")
    ax.grid(True, alpha=0.3)
    line_handles, _ = ax.get_legend_handles_labels()
    ax.legend(handles=line_handles + handles, loc="upper right", fontsize="small", framealpha=0.85)
    return save_figure(path, fig)


def draw_identities(path: str | Path, dictionary: IdentityDictionary, ref_map: ReferenceMap | None = None) -> Path:
    """The dictionary's identities as ground quads with their ids, coloured by detections, as a PNG
    (paper Fig. 8): over `ref_map` (cropped to them, read window-wise) or on lon/lat axes at 1:1 ground aspect."""
    from matplotlib.collections import PolyCollection

    quads = np.array([np.asarray(i.corners_latlon, float) for i in dictionary.identities]).reshape(-1, 4, 2)
    centres = dictionary.centers_latlon()
    counts = np.array([len(i.detections) for i in dictionary.identities], float)
    if ref_map is not None:
        qx, qy = ref_map.latlon_to_pixel(quads[..., 0], quads[..., 1])
        cx, cy = ref_map.latlon_to_pixel(centres[:, 0], centres[:, 1])
    else:
        qx, qy, cx, cy = quads[..., 1], quads[..., 0], centres[:, 1], centres[:, 0]
    mid_lat = float(centres[:, 0].mean()) if centres.size else 0.0
    stretch = 1.0 if ref_map is not None else 1.0 / math.cos(math.radians(mid_lat))
    aspect = stretch * np.ptp(qy) / np.ptp(qx) if qx.size and np.ptp(qx) > 0 else 1.0
    fig = Figure(figsize=(9.0, float(np.clip(7.0 * aspect, 3.5, 9.0)) + 1.2), layout="constrained")
    ax = fig.add_subplot()
    if ref_map is not None:
        if qx.size:
            margin = max(20.0, 0.05 * max(np.ptp(qx), np.ptp(qy)))
            u0, u1 = max(0.0, np.floor(qx.min() - margin)), min(ref_map.width, np.ceil(qx.max() + margin))
            v0, v1 = max(0.0, np.floor(qy.min() - margin)), min(ref_map.height, np.ceil(qy.max() + margin))
        else:
            u0, v0, u1, v1 = 0.0, 0.0, float(ref_map.width), float(ref_map.height)
    _backdrop(ax, ref_map, (u0, v0, u1, v1) if ref_map is not None else None, stretch)
    if counts.size:
        quads_xy = PolyCollection(np.stack([qx, qy], axis=-1), array=counts, cmap="viridis", facecolor="none",
                                  linewidth=1.2, zorder=3)   # no face: the colour map goes to the edges
        ax.add_collection(quads_xy)
        ax.autoscale_view()
        fig.colorbar(quads_xy, ax=ax, shrink=0.8, label="detections per identity")
        if counts.size <= 600:   # more ids than that are unreadable at this size
            size = 7 if counts.size <= 100 else 5
            for x, y, ident in zip(cx, cy, dictionary.identities):
                ax.annotate(str(ident.id), (x, y), fontsize=size, ha="center", va="center", color="black",
                            bbox={"boxstyle": "round,pad=0.1", "facecolor": "white", "alpha": 0.7, "linewidth": 0},
                            zorder=4)
    n_det = int(counts.sum())
    ax.set_title(f"{Path(dictionary.source.get('flight', 'dictionary')).name}: {counts.size} identities, {n_det} detections"
                 + (f" ({n_det / counts.size:.1f} per identity)" if counts.size else ""))
    return save_figure(path, fig)


def _backdrop(ax, ref_map, window, stretch: float) -> None:
    """The map crop `window` (u0, v0, u1, v1) under a plot, or plain lat/lon axes without a map."""
    if ref_map is not None:
        u0, v0, u1, v1 = window
        if u1 > u0 and v1 > v0:
            ax.imshow(ref_map.read_window(u0, v0, u1, v1), extent=(u0, u1, v1, v0), interpolation="bilinear")
            ax.set_xlim(u0, u1)
            ax.set_ylim(v1, v0)
        ax.set_xlabel("map column (px)")
        ax.set_ylabel("map row (px)")
    else:
        ax.set_aspect(stretch)
        ax.set_xlabel("longitude (deg)")
        ax.set_ylabel("latitude (deg)")
        ax.ticklabel_format(useOffset=False, style="plain")
        ax.grid(True, alpha=0.3)
