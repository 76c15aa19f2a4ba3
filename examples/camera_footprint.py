"""Render one frame over a small synthetic world and find a parked car in it by geometry alone.

    python examples/camera_footprint.py OUT_DIR

Writes OUT_DIR/world (a 200 m world), OUT_DIR/flight (a short flight) and
OUT_DIR/car_in_frame.png: the busiest frame, with every car's known ground position drawn
(red) where the camera model says it must appear, and the simulator's label boxes (blue).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2

from keyregion.camera import Pose, footprint, ground_to_image, gsd_m
from keyregion.flight import Flight, frame_name
from keyregion.sim.fly import FlightConfig, simulate_flight
from keyregion.sim.world import WorldConfig, load_world, make_world, write_world


def main(out: Path) -> None:
    write_world(make_world(WorldConfig(seed=3, size_m=200.0, gsd_m=0.05, map_gsd_m=0.3)), out / "world", overwrite=True)
    world = load_world(out / "world")
    simulate_flight(world, FlightConfig(altitude_m=50.0, area_m=60.0, attitude_jitter_deg=0.0), out / "flight",
                    overwrite=True)
    flight = Flight.open(out / "flight")
    labels = json.loads((out / "flight" / "labels.json").read_text())
    frame = max(flight.frames, key=lambda f: len(labels[frame_name(f)]))  # the busiest frame
    truth = flight.truth()[frame]
    e, n = world.frame.to_enu(truth.lat, truth.lon)
    pose = Pose(e, n, truth.alt_m, truth.heading_deg)
    print(f"frame {frame}: {gsd_m(flight.camera, pose):.3f} m/px, footprint corners (e, n):\n{footprint(flight.camera, pose).round(1)}")
    image = cv2.cvtColor(flight.read_frame(frame), cv2.COLOR_RGB2BGR)
    for box in labels[frame_name(frame)]:
        x1, y1, x2, y2 = (int(round(v)) for v in box["bbox_xyxy"])
        cv2.rectangle(image, (x1, y1), (x2, y2), (255, 200, 0), 1)
    for car in world.cars:
        u, v = ground_to_image(flight.camera, pose, [car.e, car.n])
        if 0 <= u < flight.camera.width and 0 <= v < flight.camera.height:
            cv2.circle(image, (int(u), int(v)), 6, (0, 0, 255), 2)
    cv2.imwrite(str(out / "car_in_frame.png"), image)
    print(f"wrote {out / 'car_in_frame.png'}")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "example-out"))
