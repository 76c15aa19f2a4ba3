import json

import numpy as np
import pytest

from keyregion.fileio import atomic_folder
from keyregion.flight import TELEMETRY_COLUMNS, TRUTH_COLUMNS, Flight, FlightError, read_truth


def test_simulated_flight_follows_the_flight_folder_contract(small_flight):
    meta = json.loads((small_flight / "flight.json").read_text())
    assert set(meta["camera"]) >= {"width", "height", "fx", "fy", "cx", "cy"}
    assert {"fps", "source", "notes"} <= set(meta)
    header = (small_flight / "telemetry.csv").read_text().splitlines()[0]
    assert header == ",".join(TELEMETRY_COLUMNS)
    assert (small_flight / "truth.csv").read_text().splitlines()[0].startswith(",".join(TRUTH_COLUMNS))
    flight = Flight.open(small_flight)
    assert flight.frames == list(range(len(flight.frames))) and len(flight.frames) >= 5
    image = flight.read_frame(0)
    assert image.shape == (flight.camera.height, flight.camera.width, 3) and image.dtype == np.uint8


def test_timestamps_increase_with_real_jitter_and_dropped_frames(small_flight):
    flight = Flight.open(small_flight)
    dt = np.diff([row.time_s for row in flight.telemetry])
    assert (dt > 0).all()
    assert dt.std() > 0.001  # never the nominal frame rate


def test_logged_telemetry_differs_from_truth_as_real_sensors_do(small_flight):
    flight = Flight.open(small_flight)
    truth = flight.truth()
    lat_err = np.array([(t.lat - r.lat) * 111_000 for t, r in zip(flight.telemetry, truth)])
    heading_err = np.array([((t.heading_deg - r.heading_deg + 180) % 360) - 180 for t, r in zip(flight.telemetry, truth)])
    assert 0.05 < np.abs(lat_err).mean() < 6.0
    assert np.abs(heading_err).mean() > 0.3


def test_missing_telemetry_file_names_the_file(small_flight, tmp_path):
    (tmp_path / "flight.json").write_text((small_flight / "flight.json").read_text())
    with pytest.raises(FlightError, match="telemetry.csv"):
        Flight.open(tmp_path)


def test_bad_telemetry_value_names_file_and_line(small_flight, tmp_path):
    import shutil
    copy = tmp_path / "f"
    shutil.copytree(small_flight, copy)
    lines = (copy / "telemetry.csv").read_text().splitlines()
    cells = lines[3].split(",")
    cells[4] = "high"
    lines[3] = ",".join(cells)
    (copy / "telemetry.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(FlightError, match=r"telemetry.csv:4: 'alt_m' is not a number"):
        Flight.open(copy)


def test_telemetry_without_a_required_column_names_the_file_and_the_contract(small_flight, tmp_path):
    (tmp_path / "flight.json").write_text((small_flight / "flight.json").read_text())
    (tmp_path / "telemetry.csv").write_text("frame,lat\n0,1\n")
    expected = ",".join(TELEMETRY_COLUMNS)
    with pytest.raises(FlightError, match=rf"telemetry.csv: missing column\(s\) time_s; expected {expected}$"):
        Flight.open(tmp_path)


def test_truth_rows_read_short_rows_as_empty_optional_values(tmp_path):
    path = tmp_path / "truth.csv"
    path.write_text(",".join(TRUTH_COLUMNS) + ",roll_deg,pitch_deg\n0,0.5,40.0,-83.0,60.0,90.0\n")
    (row,) = read_truth(path)
    assert (row.frame, row.time_s, row.heading_deg, row.roll_deg, row.pitch_deg) == (0, 0.5, 90.0, None, None)
    path.write_text(",".join(TRUTH_COLUMNS) + "\n0,0.5,40.0,-83.0,,90.0\n")
    with pytest.raises(FlightError, match=r"truth.csv:2: empty 'alt_m'"):
        read_truth(path)


def test_not_a_flight_folder_says_how_to_make_one(tmp_path):
    with pytest.raises(FlightError, match="kr-sim flight or kr-import"):
        Flight.open(tmp_path)


def test_atomic_folder_keeps_the_old_folder_when_writing_fails(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    with pytest.raises(RuntimeError):
        with atomic_folder(out, overwrite=True) as tmp:
            (tmp / "half.txt").write_text("half")
            raise RuntimeError("boom")
    assert (out / "keep.txt").read_text() == "precious"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_atomic_folder_refuses_to_replace_without_overwrite(tmp_path):
    from keyregion.errors import InputError
    (tmp_path / "out").mkdir()
    with pytest.raises(InputError, match="--overwrite"):
        with atomic_folder(tmp_path / "out"):
            pass
