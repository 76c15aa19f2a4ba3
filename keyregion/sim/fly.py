"""Fly a simulated drone over a world: true poses, sensor logs as real sensors log them, frames.

What is simulated, and why it matters downstream:
- timestamps jitter and frames drop now and then, so a filter must use the real time step;
- the camera shakes in roll and pitch (logged by the IMU with its own noise), and may sit on a
  fixed forward-tilted mount that is *not* logged, as on real DJI flights;
- GPS drifts by 1–3 m (a Gauss–Markov process, as real receivers do), the compass has noise
  and a slowly wandering bias (real flights drift up to ±13° from the logged yaw), and the
  barometric height has noise and bias;
- frames are rendered through the camera model from the flight-day orthophoto, then blurred,
  noised and JPEG-compressed; a share of the cars may have moved since the mapping flight.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from ..camera import Intrinsics, Pose, footprint, gsd_m, ground_to_image_homography
from ..errors import InputError
from ..fileio import atomic_folder
from ..flight import (TELEMETRY_COLUMNS, TRUTH_COLUMNS, TelemetryRow, TruthRow, frame_name, read_image, write_frame,
                      write_metadata, write_rows)
from .paths import PATHS, make_path
from .render import draw_cars
from .scene import Car, sample_car
from .world import World

FEET = 0.3048


@dataclass(frozen=True)
class FlightConfig:
    """Every knob of a simulated flight in one place; defaults are a DJI-class drone at 300 ft."""

    path: str = "lawnmower"
    altitude_m: float = 300 * FEET
    speed_mps: float = 8.0
    fps: float = 1.0
    width: int = 1280
    height: int = 720
    hfov_deg: float = 70.0
    area_m: float | None = None          # side of the square flown over, centred; None: as large as fits
    line_overlap: float = 0.3            # lawnmower side overlap
    camera_tilt_deg: float = 0.0         # fixed forward mount tilt, not logged
    attitude_jitter_deg: float = 1.0     # true roll/pitch shake (1 sigma)
    blur: int = 0                        # Gaussian kernel size (0, 3, 5, 7 as in the paper)
    noise_sigma: float = 2.0             # sensor noise, grey levels
    jpeg_quality: int = 90
    exposure: float = 1.0
    moved_fraction: float = 0.0
    removed_fraction: float = 0.0
    added_fraction: float = 0.0
    gps_sigma_m: float = 1.5
    gps_denied: bool = False             # leave lat/lon empty in the log
    heading_noise_deg: float = 2.0
    heading_bias_deg: float = 5.0
    baro_sigma_m: float = 0.5
    imu_sigma_deg: float = 0.2
    time_jitter_s: float = 0.01
    drop_rate: float = 0.03              # share of frames the recorder drops (doubles a time step)
    video: bool = False
    seed: int = 0

    def validate(self) -> None:
        checks = [
            (self.path in PATHS, f"unknown path {self.path!r}; choose one of {', '.join(PATHS)}"),
            (10.0 <= self.altitude_m <= 1000.0, f"altitude {self.altitude_m:.1f} m is out of range (10 to 1000 m)"),
            (0.5 <= self.speed_mps <= 40.0, f"speed {self.speed_mps} m/s is out of range (0.5 to 40)"),
            (0.05 <= self.fps <= 60.0, f"frame rate {self.fps} is out of range (0.05 to 60 fps)"),
            (16 <= self.width <= 8192 and 16 <= self.height <= 8192,
             f"frame width × height {self.width}×{self.height} must be 16 to 8192 pixels each"),
            (10.0 <= self.hfov_deg <= 150.0, f"field of view {self.hfov_deg} deg is out of range (10 to 150)"),
            (self.blur == 0 or (self.blur % 2 == 1 and self.blur <= 31), f"blur {self.blur} must be 0 or an odd kernel size up to 31"),
            (1 <= self.jpeg_quality <= 100, "JPEG quality must be 1 to 100"),
            (0.0 <= self.camera_tilt_deg <= 45.0, "camera tilt must be 0 to 45 degrees"),
            (all(0.0 <= f <= 1.0 for f in (self.moved_fraction, self.removed_fraction, self.added_fraction)),
             "moved/removed/added fractions must be between 0 and 1"),
            (0.0 <= self.noise_sigma <= 100.0, f"noise {self.noise_sigma} must be 0 to 100 grey levels"),
            (0.05 <= self.exposure <= 10.0, f"exposure {self.exposure} must be 0.05 to 10"),
            (0.0 <= self.gps_sigma_m <= 100.0, f"GPS sigma {self.gps_sigma_m} m must be 0 to 100 m"),
            (0.0 <= self.attitude_jitter_deg <= 30.0,
             f"attitude jitter {self.attitude_jitter_deg} deg must be 0 to 30 degrees"),
            (self.area_m is None or 1.0 <= self.area_m <= 100_000.0, f"area {self.area_m} m must be 1 to 100000 m"),
        ]
        for ok, message in checks:
            if not ok:
                raise InputError(message)

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics.from_fov(self.width, self.height, self.hfov_deg)


def gauss_markov(rng: np.random.Generator, times: np.ndarray, sigma: float, tau_s: float) -> np.ndarray:
    """A stationary first-order Gauss–Markov process: correlated drift, the shape of real sensor errors."""
    x = np.empty(len(times))
    x[0] = rng.normal(0.0, sigma)
    for i in range(1, len(times)):
        a = math.exp(-(times[i] - times[i - 1]) / tau_s)
        x[i] = a * x[i - 1] + math.sqrt(1 - a * a) * rng.normal(0.0, sigma)
    return x


def flight_area(world: World, config: FlightConfig) -> tuple[float, float, float, float]:
    """The square flown over: centred, and inset so every frame stays inside the world raster."""
    intr = config.intrinsics
    reach = config.altitude_m * math.tan(math.radians(config.hfov_deg / 2)) * math.hypot(1, intr.height / intr.width)
    reach += config.altitude_m * math.tan(math.radians(config.camera_tilt_deg + 3 * config.attitude_jitter_deg))
    half = min(world.scene.width_m, world.scene.height_m) / 2 - reach - 5.0
    if half < 10.0:
        raise InputError(f"the world is too small to fly at {config.altitude_m:.0f} m: frames would leave it; "
                         "fly lower or make a larger world (kr-sim world --size-m)")
    if config.area_m is not None:
        if config.area_m < 10.0:
            raise InputError(f"area {config.area_m} m is too small to fly a path over; use at least 10 m")
        half = min(half, config.area_m / 2)
    return (-half, -half, half, half)


def change_cars(world: World, config: FlightConfig, rng: np.random.Generator) -> tuple[list[Car], bool]:
    """Move, remove and add cars since the mapping flight (the same lots, later that afternoon)."""
    cars = list(world.cars)
    if not (config.moved_fraction or config.removed_fraction or config.added_fraction):
        return cars, False
    taken = {(round(c.e), round(c.n)) for c in cars}
    free = [s for s in world.scene.stalls if (round(s.e), round(s.n)) not in taken]
    rng.shuffle(free)
    order = rng.permutation(len(cars))
    n_removed = int(round(config.removed_fraction * len(cars)))
    n_moved = int(round(config.moved_fraction * len(cars)))
    removed = set(order[:n_removed].tolist())
    moved = order[n_removed:n_removed + n_moved].tolist()
    out = []
    for i, car in enumerate(cars):
        if i in removed:
            continue
        if i in moved and free:
            spot = sample_car(rng, car.id, free.pop())
            car = replace(car, e=spot.e, n=spot.n, heading_deg=spot.heading_deg)
        out.append(car)
    next_id = max((c.id for c in world.cars + world.reference_cars), default=0) + 1
    for k in range(int(round(config.added_fraction * len(cars)))):
        if not free:
            break
        out.append(sample_car(rng, next_id + k, free.pop()))
    return out, True


def render_frame(scene_rgb: np.ndarray, world: World, intr: Intrinsics, pose: Pose, config: FlightConfig,
                 rng: np.random.Generator, supersample: int = 2) -> np.ndarray:
    """Project the orthophoto into the camera (supersampled, then area-averaged like a sensor)."""
    gsd = world.config.gsd_m
    pix_to_ground = np.array(world.transform(gsd)).reshape(3, 3)
    ss = np.diag([supersample, supersample, 1.0])
    half = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])  # OpenCV puts pixel centres at integers
    m = np.linalg.inv(half) @ ss @ ground_to_image_homography(intr, pose) @ pix_to_ground @ half
    big = cv2.warpPerspective(scene_rgb, m, (intr.width * supersample, intr.height * supersample),
                              flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    img = cv2.resize(big, (intr.width, intr.height), interpolation=cv2.INTER_AREA).astype(np.float32)
    yy, xx = np.mgrid[0:intr.height, 0:intr.width].astype(np.float32)
    r2 = ((xx - intr.cx) ** 2 + (yy - intr.cy) ** 2) / (intr.cx ** 2 + intr.cy ** 2)
    img *= (config.exposure * rng.uniform(0.97, 1.03) * (1.0 - 0.22 * r2))[..., None]
    if config.blur:
        img = cv2.GaussianBlur(img, (config.blur, config.blur), 0)
    if config.noise_sigma:
        img += rng.normal(0.0, config.noise_sigma, img.shape).astype(np.float32)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def car_corners(cars: list[Car] | tuple[Car, ...]) -> np.ndarray:
    """Ground corners (N, 4, 2) of each car's body: front-left, front-right, rear-right, rear-left."""
    h = np.radians([c.heading_deg for c in cars])
    fwd = np.stack([np.sin(h), np.cos(h)], axis=1) * (np.array([c.length_m for c in cars]) / 2)[:, None]
    right = np.stack([np.cos(h), -np.sin(h)], axis=1) * (np.array([c.width_m for c in cars]) / 2)[:, None]
    centre = np.array([[c.e, c.n] for c in cars])
    return np.stack([centre + fwd - right, centre + fwd + right, centre - fwd + right, centre - fwd - right], axis=1)


def car_labels(intr: Intrinsics, pose: Pose, cars: list[Car], corners: np.ndarray,
               min_visible: float = 0.4) -> list[dict]:
    """Axis-aligned image boxes of the cars in view (the body, not its shadow): detection ground truth.

    A car cut by the frame edge is kept, clipped, while at least `min_visible` of its box is inside.
    """
    near = np.hypot(corners[:, 0, 0] - pose.e, corners[:, 0, 1] - pose.n) < 4 * pose.height_m + 20
    if not near.any():
        return []
    idx = np.flatnonzero(near)
    pts = corners[idx].reshape(-1, 2)
    proj = ground_to_image_homography(intr, pose) @ np.vstack([pts.T, np.ones(len(pts))])
    in_front = (proj[2] > 0).reshape(-1, 4).all(axis=1)
    uv = (proj[:2] / np.where(proj[2] > 0, proj[2], 1.0)).T.reshape(-1, 4, 2)
    labels = []
    for k, box_pts, ok in zip(idx, uv, in_front):
        if not ok:
            continue
        x1, y1 = box_pts.min(axis=0)
        x2, y2 = box_pts.max(axis=0)
        cx1, cy1, cx2, cy2 = max(x1, 0.0), max(y1, 0.0), min(x2, intr.width), min(y2, intr.height)
        if cx2 <= cx1 or cy2 <= cy1:
            continue
        visible = (cx2 - cx1) * (cy2 - cy1) / ((x2 - x1) * (y2 - y1))
        if visible >= min_visible:
            labels.append({"bbox_xyxy": [round(float(v), 2) for v in (cx1, cy1, cx2, cy2)], "class": "car",
                           "car_id": cars[k].id, "kind": cars[k].kind, "visible": round(float(visible), 3)})
    return labels


def path_picture(world: World, positions: np.ndarray, footprints: list[np.ndarray]) -> np.ndarray:
    """The flown path (red, its start green) and every tenth frame's footprint (white) over the world preview."""
    out = read_image(world.root / "preview.png")
    scale = out.shape[1] / world.scene.width_m

    def to_px(en: np.ndarray) -> np.ndarray:
        px = np.stack([(en[:, 0] + world.scene.width_m / 2) * scale, (world.scene.height_m / 2 - en[:, 1]) * scale], 1)
        return np.round(px).astype(np.int32)

    thick = max(2, round(min(out.shape[:2]) / 400))
    for quad in footprints:
        cv2.polylines(out, [to_px(quad)], True, (255, 255, 255), max(1, thick // 2), cv2.LINE_AA)
    path_px = to_px(positions)
    cv2.polylines(out, [path_px], False, (255, 40, 40), thick, cv2.LINE_AA)
    cv2.circle(out, tuple(int(v) for v in path_px[0]), 3 * thick, (40, 255, 40), -1, cv2.LINE_AA)
    return out


def simulate_flight(world: World, config: FlightConfig, out: str | Path, overwrite: bool = False,
                    progress: bool = True) -> dict:
    """Write a flight folder over `world`; returns a summary (frames, length, seconds, warnings)."""
    from ..progress import bar as progress_bar

    config.validate()
    start = time.perf_counter()
    rng = np.random.default_rng([config.seed, 11])
    intr = config.intrinsics
    area = flight_area(world, config)
    cross_track = 2 * config.altitude_m * math.tan(math.radians(config.hfov_deg / 2))
    path = make_path(config.path, area, cross_track * (1 - config.line_overlap), rng)

    # time: nominal steps, jitter, and the occasional dropped frame
    steps = np.where(rng.random(100_000) < config.drop_rate, 2.0, 1.0) / config.fps
    steps = steps + rng.normal(0, config.time_jitter_s, steps.shape)
    times = np.concatenate([[0.0], np.cumsum(np.maximum(steps, 0.2 / config.fps))])
    times = times[times * config.speed_mps <= path.length_m]
    positions, headings = path.at(times * config.speed_mps)
    yaw = (headings + gauss_markov(rng, times, 1.0, 3.0)) % 360.0
    roll = gauss_markov(rng, times, config.attitude_jitter_deg, 2.0)
    pitch = gauss_markov(rng, times, config.attitude_jitter_deg, 2.0)
    height = config.altitude_m + gauss_markov(rng, times, 0.4, 20.0)
    poses = [Pose(float(e), float(n), float(h), float(y), float(r), float(p), config.camera_tilt_deg)
             for (e, n), h, y, r, p in zip(positions, height, yaw, roll, pitch)]

    frame = world.frame
    lat, lon = frame.to_latlon(positions[:, 0], positions[:, 1])
    gps_e = positions[:, 0] + gauss_markov(rng, times, config.gps_sigma_m, 20.0) + rng.normal(0, 0.3, len(times))
    gps_n = positions[:, 1] + gauss_markov(rng, times, config.gps_sigma_m, 20.0) + rng.normal(0, 0.3, len(times))
    gps_lat, gps_lon = frame.to_latlon(gps_e, gps_n)
    logged_heading = yaw + gauss_markov(rng, times, config.heading_bias_deg, 300.0) \
        + rng.normal(0, config.heading_noise_deg, len(times))
    logged_alt = height + gauss_markov(rng, times, config.baro_sigma_m * 2, 100.0) \
        + rng.normal(0, config.baro_sigma_m, len(times))
    logged_roll = roll + rng.normal(0, config.imu_sigma_deg, len(times))
    logged_pitch = pitch + rng.normal(0, config.imu_sigma_deg, len(times))
    telemetry = [
        TelemetryRow(i, float(t), None if config.gps_denied else float(la), None if config.gps_denied else float(lo),
                     float(a), float(h % 360.0), float(r), float(p))
        for i, (t, la, lo, a, h, r, p) in enumerate(zip(times, gps_lat, gps_lon, logged_alt, logged_heading,
                                                         logged_roll, logged_pitch))
    ]
    truth = [TruthRow(i, float(t), float(la), float(lo), float(h), float(y), float(r), float(p))
             for i, (t, la, lo, h, y, r, p) in enumerate(zip(times, lat, lon, height, yaw, roll, pitch))]

    cars, changed = change_cars(world, config, np.random.default_rng([config.seed, 13]))
    scene_rgb = world.ground_image()
    draw_cars(scene_rgb, cars, world.light, world.config.gsd_m, world.scene.width_m, world.scene.height_m)
    warnings = []
    frame_gsd = gsd_m(intr, Pose(0.0, 0.0, config.altitude_m, 0.0))
    if frame_gsd < world.config.gsd_m:
        warnings.append(f"frames ({frame_gsd:.3f} m/px) are finer than the world ({world.config.gsd_m} m/px): "
                        "they will look soft; make the world with a smaller --gsd")
    with atomic_folder(out, overwrite) as tmp:
        (tmp / "frames").mkdir()
        writer = None
        if config.video:
            writer = cv2.VideoWriter(str(tmp / "flight.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), config.fps,
                                     (intr.width, intr.height))
        corners = car_corners(cars)
        labels = {}
        frames = progress_bar(poses, desc=f"flight {Path(out).name}", unit="frame", disable=not progress)
        for i, pose in enumerate(frames):
            image = render_frame(scene_rgb, world, intr, pose, config, rng)
            write_frame(tmp, i, image, config.jpeg_quality)
            labels[frame_name(i)] = car_labels(intr, pose, cars, corners)
            if writer is not None:
                writer.write(cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        if writer is not None:
            writer.release()
        write_rows(tmp / "telemetry.csv", telemetry, TELEMETRY_COLUMNS)
        write_rows(tmp / "truth.csv", truth, TRUTH_COLUMNS + ("roll_deg", "pitch_deg"))
        (tmp / "labels.json").write_text(json.dumps(labels) + "\n")
        picture = path_picture(world, positions, [footprint(intr, p) for p in poses[::10]])
        if not cv2.imwrite(str(tmp / "path.png"), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {tmp / 'path.png'}")
        if changed:
            (tmp / "cars.json").write_text(json.dumps({"cars": world.cars_to_json(cars)}, indent=1) + "\n")
        write_metadata(tmp, intr, config.fps, "kr-sim", f"simulated {config.path} flight at {config.altitude_m:.1f} m",
                       world=os.path.relpath(world.root, os.path.abspath(out)) if world.root else None, simulation=asdict(config),
                       frame_gsd_m=round(frame_gsd, 4))
    return {"flight": str(out), "frames": len(poses), "path": config.path, "length_m": round(path.length_m, 1),
            "duration_s": round(float(times[-1]), 2), "altitude_m": round(config.altitude_m, 2),
            "frame_gsd_m": round(frame_gsd, 4), "cars_changed": changed,
            "seconds": round(time.perf_counter() - start, 2), "warnings": warnings}
