"""A stand-in autopilot for the live tests, run as its own process: plays a telemetry CSV
(`time_s,alt_m,heading_deg,roll_deg,pitch_deg`, time from the start of the video) over MAVLink 2
as ATTITUDE and GLOBAL_POSITION_INT, with a HEARTBEAT, the way a flight controller streams them.

It waits for the ground station's HEARTBEAT before its flight clock starts (the listener is then
up), stamps `time_boot_ms` as if it had booted `--boot-s` earlier, and interpolates the rows at
`--rate` Hz with numpy (heading the short way round) — not with keyregion's own code.

    python tests/autopilot_player.py udpout:127.0.0.1:PORT telemetry.csv [--rate 20] [--boot-s 7]
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import sys
import time

import numpy as np


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("url")
    parser.add_argument("csv")
    parser.add_argument("--rate", type=float, default=20.0)
    parser.add_argument("--boot-s", type=float, default=7.0)
    parser.add_argument("--wait-s", type=float, default=60.0, help="give up without a ground station after this")
    args = parser.parse_args()
    with open(args.csv, newline="") as fh:
        rows = [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]
    t = np.array([r["time_s"] for r in rows])
    columns = {name: np.array([r[name] for r in rows]) for name in ("alt_m", "roll_deg", "pitch_deg")}
    columns["heading_deg"] = np.degrees(np.unwrap(np.radians([r["heading_deg"] for r in rows])))

    os.environ["MAVLINK20"] = "1"
    os.environ["MAVLINK_DIALECT"] = "common"
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(args.url, source_system=1, source_component=1, dialect="common")
    mav = conn.mav

    def heartbeat() -> None:
        mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_QUADROTOR, mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                           mavutil.mavlink.MAV_STATE_ACTIVE)

    give_up = time.monotonic() + args.wait_s
    while True:   # a ground station's heartbeat says the listener is up
        heartbeat()
        msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.1)
        if msg is not None and msg.get_srcSystem() == 255:
            break
        if time.monotonic() > give_up:
            print("no ground station", file=sys.stderr)
            return 1
    start = time.monotonic()
    beat = start
    period = 1.0 / args.rate
    k = 0
    while (elapsed := time.monotonic() - start) <= t[-1] + 1.0:
        at = min(elapsed, t[-1])
        value = {name: float(np.interp(at, t, col)) for name, col in columns.items()}
        boot_ms = int((args.boot_s + elapsed) * 1000)
        mav.attitude_send(boot_ms, math.radians(value["roll_deg"]), math.radians(value["pitch_deg"]),
                          math.radians((value["heading_deg"] + 180.0) % 360.0 - 180.0), 0.0, 0.0, 0.0)
        mav.global_position_int_send(boot_ms, 0, 0, 0, int(value["alt_m"] * 1000), 0, 0, 0,
                                     int(round(value["heading_deg"] % 360.0 * 100)) % 36000)
        if time.monotonic() - beat >= 1.0:
            heartbeat()
            beat += 1.0
        conn.recv_match(blocking=False)   # keep the socket drained
        k += 1
        time.sleep(max(0.0, start + k * period - time.monotonic()))
    conn.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
