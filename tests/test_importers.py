"""kr-import: photos, video + SRT/CSV and parameter-file folders become valid flight folders;
bad telemetry is one line naming the file and line, with exit 2 and nothing left behind."""

from __future__ import annotations

import csv
import io
import json
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from keyregion.cli.import_ import main
from PIL import ExifTags, Image
from scipy.spatial.transform import Rotation

from keyregion.camera import Pose, rotation_enu_from_camera
from keyregion.errors import InputError
from keyregion.flight import Flight, TelemetryRow
from keyregion.geo import LocalFrame
from keyregion.importers import (
    TelemetryError,
    camera_attitude,
    import_photos,
    read_srt,
    read_telemetry_csv,
    resample,
    track_headings,
)

REAL = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real"
ENU_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def run(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return exit_info.value.code, out, err


def summary_of(out: str) -> dict:
    return json.loads(out.strip().splitlines()[-1])


def dms(value: float) -> tuple[float, float, float]:
    value = abs(value)
    d, m = int(value), int(value * 60) % 60
    return float(d), float(m), round((value - d - m / 60) * 3600, 4)


XMP_NAMESPACES = {"drone-dji": "http://www.dji.com/drone-dji/1.0/", "Camera": "http://pix4d.com/camera/1.0/"}


def xmp_packet(values: dict[str, float], as_elements: bool = False) -> bytes:
    """An XMP packet holding `prefix:Key` numbers, as attributes or as elements."""
    if as_elements:
        body = "".join(f"<{k}>{v:+.2f}</{k}>" for k, v in values.items())
        desc = f'<rdf:Description rdf:about="Meta Data">{body}</rdf:Description>'
    else:
        attrs = " ".join(f'{k}="{v:+.2f}"' for k, v in values.items())
        desc = f'<rdf:Description rdf:about="Meta Data" {attrs}></rdf:Description>'
    namespaces = " ".join(f'xmlns:{prefix}="{uri}"' for prefix, uri in XMP_NAMESPACES.items())
    return (f'<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#" '
            f'{namespaces}>{desc}</rdf:RDF></x:xmpmeta>').encode()


def make_photo(path: Path, *, lat: float | None = -33.5, lon: float | None = -70.25, taken="2023:03:22 12:20:16",
               subsec="50", rel_alt=100.0, flight_yaw=-90.0, gimbal=(0.0, 0.0, 0.0), size=(64, 48), model="FC7303",
               focal_35mm: int | None = 24, focal_mm=4.49, xmp_elements=False, make="DJI",
               gps_alt: float | None = None, xmp: dict[str, float] | None = None) -> Path:
    """A small JPEG with drone-like EXIF (GPS with refs and GPSAltitude, time, lens) and an XMP APP1
    segment: DJI's tags unless `xmp` gives others (`{}`: no XMP at all)."""
    rng = np.random.default_rng(len(path.name))
    image = Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))
    exif = Image.Exif()
    exif[ExifTags.Base.Make], exif[ExifTags.Base.Model] = make + "\x00\x00", model + "\x00\x00"
    sub = exif.get_ifd(ExifTags.IFD.Exif)
    if taken:
        sub[ExifTags.Base.DateTimeOriginal], sub[ExifTags.Base.SubsecTimeOriginal] = taken, subsec
    sub[ExifTags.Base.FocalLength] = focal_mm
    if focal_35mm:
        sub[ExifTags.Base.FocalLengthIn35mmFilm] = focal_35mm
    if lat is not None:
        gps = exif.get_ifd(ExifTags.IFD.GPSInfo)
        gps[1], gps[2], gps[3], gps[4] = "S" if lat < 0 else "N", dms(lat), "W" if lon < 0 else "E", dms(lon)
        if gps_alt is not None:
            gps[5], gps[6] = b"\x01" if gps_alt < 0 else b"\x00", abs(gps_alt)
    buf = io.BytesIO()
    image.save(buf, "JPEG", exif=exif, quality=95)
    if xmp is None:
        xmp = {f"drone-dji:{k}": v for k, v in {
            "RelativeAltitude": rel_alt, "FlightYawDegree": flight_yaw, "FlightPitchDegree": -5.0,
            "FlightRollDegree": 3.0, "GimbalYawDegree": gimbal[0], "GimbalPitchDegree": gimbal[1],
            "GimbalRollDegree": gimbal[2]}.items()}
    data = buf.getvalue()
    if xmp:
        payload = b"http://ns.adobe.com/xap/1.0/\x00" + xmp_packet(xmp, xmp_elements)
        data = data[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + data[2:]
    path.write_bytes(data)
    return path


def read_csv(path: Path) -> list[dict]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


# -- photos ---------------------------------------------------------------------------------

def test_photos_give_gps_height_heading_and_gimbal_pitch_in_capture_order(tmp_path, capsys):
    src = tmp_path / "photos"
    src.mkdir()
    # names against capture order: the later photo sorts first by name
    make_photo(src / "a_late.jpg", lat=-33.5001, lon=-70.2501, taken="2023:03:22 12:20:18", subsec="25",
               rel_alt=101.5, gimbal=(90.0, -70.0, 0.0))
    make_photo(src / "b_early.jpg", lat=-33.5, lon=-70.25, subsec="50", rel_alt=100.0, gimbal=(-90.0, -90.0, 0.0))
    make_photo(src / "c_nogps.jpg", lat=None, taken="2023:03:22 12:20:20", subsec="0", gimbal=(0.0, -90.0, 0.0))
    code, out, err = run(["photos", src, tmp_path / "f", "--json", "-q"], capsys)
    assert code == 0, err
    summary = summary_of(out)
    assert summary["frames"] == 3 and summary["with_gps"] == 2
    assert any("no GPS" in w for w in summary["warnings"])
    flight = Flight.open(tmp_path / "f")
    early, late, nogps = flight.telemetry
    assert [f["file"] for f in flight.meta["frames"]] == ["b_early.jpg", "a_late.jpg", "c_nogps.jpg"]
    assert early.time_s == 0.0 and late.time_s == pytest.approx(1.75) and nogps.time_s == pytest.approx(3.5)
    assert early.lat == pytest.approx(-33.5, abs=1e-6) and early.lon == pytest.approx(-70.25, abs=1e-6)
    assert late.lat == pytest.approx(-33.5001, abs=1e-6) and late.alt_m == pytest.approx(101.5)
    assert early.heading_deg == pytest.approx(270.0) and early.pitch_deg == pytest.approx(0.0, abs=1e-9)
    assert late.heading_deg == pytest.approx(90.0) and late.pitch_deg == pytest.approx(20.0)
    assert late.roll_deg == pytest.approx(0.0, abs=1e-9)
    assert nogps.lat is None and nogps.lon is None and nogps.heading_deg == pytest.approx(0.0, abs=1e-9)
    assert flight.camera.fx == pytest.approx(24 / 36 * 64) and (flight.camera.cx, flight.camera.cy) == (32.0, 24.0)


def test_photo_frames_are_copied_byte_for_byte_without_resizing(tmp_path):
    src = tmp_path / "photos"
    src.mkdir()
    photo = make_photo(src / "DJI_0001.JPG")
    import_photos(src, tmp_path / "f")
    assert (tmp_path / "f" / "frames" / "000000.jpg").read_bytes() == photo.read_bytes()


def test_max_width_resizes_frames_and_scales_the_intrinsics(tmp_path, capsys):
    src = tmp_path / "photos"
    src.mkdir()
    make_photo(src / "DJI_0001.JPG", size=(400, 224))
    code, out, _ = run(["photos", src, tmp_path / "f", "--max-width", "100", "--json", "-q"], capsys)
    assert code == 0
    flight = Flight.open(tmp_path / "f")
    assert flight.read_frame(0).shape == (56, 100, 3)
    assert (flight.camera.width, flight.camera.height) == (100, 56)
    assert flight.camera.fx == pytest.approx(24 / 36 * 400 / 4) and flight.camera.cx == 50.0
    assert summary_of(out)["camera"]["fx"] == pytest.approx(flight.camera.fx)


def test_unrecorded_gimbal_means_nadir_with_flight_yaw_and_a_note(tmp_path):
    src = tmp_path / "photos"
    src.mkdir()
    make_photo(src / "DJI_0001.JPG", flight_yaw=-0.5, gimbal=(0.0, 0.0, 0.0), xmp_elements=True)
    summary = import_photos(src, tmp_path / "f")
    flight = Flight.open(tmp_path / "f")
    (row,) = flight.telemetry
    assert row.heading_deg == pytest.approx(359.5) and row.pitch_deg == 0.0 and row.roll_deg == 0.0
    assert row.alt_m == pytest.approx(100.0)  # read from the element form of the XMP too
    assert "attitude is not recorded" in flight.notes and "--georef telemetry" in flight.notes
    assert any("attitude not recorded" in w for w in summary.warnings)


def test_focal_length_from_the_camera_table_or_the_options(tmp_path, capsys):
    src = tmp_path / "photos"
    src.mkdir()
    make_photo(src / "DJI_0001.JPG", focal_35mm=None, size=(100, 56))
    import_photos(src, tmp_path / "table")
    assert Flight.open(tmp_path / "table").camera.fx == pytest.approx(4.49 / 6.17 * 100)
    import_photos(src, tmp_path / "sensor", sensor_width_mm=4.49)
    assert Flight.open(tmp_path / "sensor").camera.fx == pytest.approx(100)
    import_photos(src, tmp_path / "fx", fx=77.0)
    assert Flight.open(tmp_path / "fx").camera.fx == 77.0
    other = tmp_path / "other"
    other.mkdir()
    make_photo(other / "IMG.JPG", focal_35mm=None, model="NOPE")
    code, _, err = run(["photos", other, tmp_path / "g", "-q"], capsys)
    assert code == 2 and "--fx" in err and "Traceback" not in err


def test_gimbal_angles_map_onto_the_pose_convention():
    assert camera_attitude(45.0, -90.0, 0.0) == pytest.approx((45.0, 0.0, 0.0), abs=1e-9)
    assert camera_attitude(45.0, -70.0, 0.0) == pytest.approx((45.0, 20.0, 0.0), abs=1e-9)
    for yaw, pitch, roll in [(30.0, -70.0, 0.0), (200.0, -80.0, 6.0), (-10.0, -60.0, -4.0)]:
        # DJI gimbal frame: x optical axis, y right, z down; our camera: x right, y down, z optical
        ned_from_gimbal = Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True).as_matrix()
        expected = ENU_FROM_NED @ ned_from_gimbal @ np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        heading, p, r = camera_attitude(yaw, pitch, roll)
        got = rotation_enu_from_camera(Pose(0.0, 0.0, 100.0, heading, roll_deg=r, pitch_deg=p))
        np.testing.assert_allclose(got, expected, atol=1e-9)


def test_a_folder_without_photos_is_refused(tmp_path, capsys):
    code, _, err = run(["photos", tmp_path, tmp_path / "f", "-q"], capsys)
    assert code == 2 and "no readable JPEG" in err and not (tmp_path / "f").exists()


SURVEY = LocalFrame(-33.5, -70.25)


def survey_positions() -> list[tuple[float, float]]:
    """Two survey lines, north along e = 0 then south along e = 30 m, 20 m between photos."""
    return [(0.0, n) for n in (0.0, 20.0, 40.0, 60.0)] + [(30.0, n) for n in (60.0, 40.0, 20.0, 0.0)]


def make_survey(src: Path, **kwargs) -> list[Path]:
    """Photos along `survey_positions`, two seconds apart, named against capture order."""
    src.mkdir()
    out = []
    for k, (e, n) in enumerate(survey_positions()):
        lat, lon = SURVEY.to_latlon(e, n)
        out.append(make_photo(src / f"IMG_{90 - k:04d}.JPG", lat=float(lat), lon=float(lon),
                              taken=f"2023:03:22 12:20:{10 + 2 * k:02d}", **kwargs))
    return out


def heading_error(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def test_track_headings_follow_the_lines_through_turns_and_hovers():
    positions = [tuple(map(float, SURVEY.to_latlon(e, n))) for e, n in survey_positions()]
    hover = [tuple(map(float, SURVEY.to_latlon(30.0, -d))) for d in (0.2, 0.4)]
    headings = track_headings([*positions[:2], None, *positions[2:], *hover])
    assert headings[2] is None  # no fix, no heading
    expected = [0.0, 0.0, None, 0.0, 0.0, 180.0, 180.0, 180.0, 180.0, 180.0, 180.0]
    for got, want in zip(headings, expected):
        assert (got is None) == (want is None) and (want is None or heading_error(got, want) < 0.1), headings
    east = [tuple(map(float, SURVEY.to_latlon(e, 0.0))) for e in (0.0, 10.0, 20.0)]
    assert [round(h) for h in track_headings(east)] == [90, 90, 90]  # the ends from their one neighbour
    assert track_headings([positions[0]]) == [None] and track_headings([positions[-1], hover[0]]) == [None, None]


def test_parrot_photos_take_the_xmp_height_and_the_heading_from_the_gps_track(tmp_path, capsys):
    make_survey(tmp_path / "photos", make="Parrot", model="ANAFI", gps_alt=321.0,
                xmp={"Camera:AboveGroundAltitude": 62.5})
    code, out, err = run(["photos", tmp_path / "photos", tmp_path / "f", "--json", "-q"], capsys)
    assert code == 0, err
    flight = Flight.open(tmp_path / "f")
    assert [r.alt_m for r in flight.telemetry] == [62.5] * 8
    assert [round(r.heading_deg) % 360 for r in flight.telemetry] == [0] * 4 + [180] * 4
    assert all(r.pitch_deg == 0.0 and r.roll_deg == 0.0 for r in flight.telemetry)
    assert "Camera:AboveGroundAltitude" in flight.notes and "heading from the GPS track" in flight.notes
    assert "assumed nadir" in flight.notes
    assert any("heading from the GPS track" in w for w in summary_of(out)["warnings"])


def test_photos_without_an_xmp_height_need_the_ground_or_take_off_elevation(tmp_path, capsys):
    src = tmp_path / "photos"
    make_survey(src, make="senseFly", model="S.O.D.A.", gps_alt=350.0, xmp={})
    code, out, err = run(["photos", src, tmp_path / "f", "-q"], capsys)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert "--ground-alt-m" in err and "--takeoff-alt-m" in err and not (tmp_path / "f").exists()
    code, out, err = run(["photos", src, tmp_path / "f", "--ground-alt-m", "250", "--json", "-q"], capsys)
    assert code == 0, err
    flight = Flight.open(tmp_path / "f")
    assert [r.alt_m for r in flight.telemetry] == pytest.approx([100.0] * 8)
    assert "GPSAltitude less the ground elevation 250 m given (--ground-alt-m)" in flight.notes
    assert "heading from the GPS track" in flight.notes
    code, _, err = run(["photos", src, tmp_path / "g", "--takeoff-alt-m", "240.5", "-q"], capsys)
    assert code == 0, err
    flight = Flight.open(tmp_path / "g")
    assert flight.telemetry[0].alt_m == pytest.approx(109.5) and "--takeoff-alt-m" in flight.notes
    for bad, says in ((["--ground-alt-m", "250", "--takeoff-alt-m", "240"], "give one"),
                      (["--ground-alt-m", "400"], "datum")):
        code, _, err = run(["photos", src, tmp_path / "h", *bad, "-q"], capsys)
        assert code == 2 and says in err and not (tmp_path / "h").exists(), err


def test_an_xmp_height_wins_over_the_gps_altitude_and_says_so(tmp_path, capsys):
    src = tmp_path / "photos"
    src.mkdir()
    make_photo(src / "DJI_0001.JPG", gps_alt=350.0)
    code, out, err = run(["photos", src, tmp_path / "f", "--ground-alt-m", "250", "--json", "-q"], capsys)
    assert code == 0, err
    assert Flight.open(tmp_path / "f").telemetry[0].alt_m == pytest.approx(100.0)
    assert any("--ground-alt-m not used" in w for w in summary_of(out)["warnings"])
    make_photo(src / "DJI_0002.JPG", lat=-33.5002, gps_alt=352.0, taken="2023:03:22 12:20:18", xmp={})
    code, out, err = run(["photos", src, tmp_path / "g", "--ground-alt-m", "250", "--json", "-q"], capsys)
    assert code == 0, err
    flight = Flight.open(tmp_path / "g")
    assert [r.alt_m for r in flight.telemetry] == pytest.approx([100.0, 102.0])
    assert "RelativeAltitude, height above take-off in 1 of 2 photos" in flight.notes
    assert "(--ground-alt-m) in 1 of 2 photos" in flight.notes
    assert flight.telemetry[1].heading_deg == pytest.approx(180.0, abs=0.1)  # the track: it flew south


# -- video ------------------------------------------------------------------------------

def make_video(path: Path, frames: int = 10, fps: float = 10.0, size=(64, 48)) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    for i in range(frames):
        writer.write(np.full((size[1], size[0], 3), 20 * i, np.uint8))
    writer.release()
    return path


def srt_block(index: int, start_s: float, text: str) -> str:
    def stamp(t):
        return f"00:00:{int(t):02d},{round((t % 1) * 1000):03d}"
    return f"{index}\n{stamp(start_s)} --> {stamp(start_s + 0.5)}\n{text}\n\n"


def mini2_line(lat: float, lon: float, alt: float) -> str:
    return (f'<font size="28">FrameCnt: 1, DiffTime: 33ms\n2023-03-22 12:20:16.123\n[iso: 100] [shutter: 1/500.0] '
            f"[fnum: 280] [ev: 0] [color_md : default] [latitude: {lat}] [longitude: {lon}] "
            f"[rel_alt: {alt} abs_alt: 310.736] </font>")


def test_video_with_srt_resamples_telemetry_to_the_kept_frames(tmp_path, capsys):
    video = make_video(tmp_path / "v.avi")
    srt = tmp_path / "v.SRT"
    srt.write_text("".join(srt_block(i + 1, 0.5 * i, mini2_line(52.0 + 0.001 * i, -1.0 - 0.002 * i, 100.0 + 10 * i))
                           for i in range(3)))
    code, out, err = run(["video", video, tmp_path / "f", "--srt", srt, "--every", "2", "--json", "-q"], capsys)
    assert code == 0, err
    flight = Flight.open(tmp_path / "f")
    assert flight.fps == pytest.approx(5.0) and len(flight.telemetry) == 5
    assert [r.time_s for r in flight.telemetry] == pytest.approx([0.0, 0.2, 0.4, 0.6, 0.8])
    row = flight.telemetry[1]  # 0.2 s: 40 % of the way from the first block to the second
    assert row.lat == pytest.approx(52.0004) and row.lon == pytest.approx(-1.0008) and row.alt_m == pytest.approx(104.0)
    assert [f["video_frame"] for f in flight.meta["frames"]] == [0, 2, 4, 6, 8]
    assert summary_of(out)["with_gps"] == 5 and flight.read_frame(0).shape == (48, 64, 3)


def test_srt_reader_knows_the_older_dji_forms(tmp_path):
    forms = {
        "spaced": "[latitude : 47.5] [longtitude : 8.5] [rel_alt: 50.0 abs_alt: 500.0]",
        "phantom": "HOME(8.4,47.4) 2017.08.05 14:11:51\nGPS(8.5,47.5,19) BAROMETER:50.0\nISO:100 Shutter:60 EV:0",
        "hs": "F/2.8, SS 320, ISO 100, EV 0, GPS (8.5, 47.5, 15), D 24.64m, H 50.00m, H.S 0.00m/s, V.S 0.00m/s",
    }
    for name, text in forms.items():
        path = tmp_path / f"{name}.SRT"
        path.write_text(srt_block(1, 0.0, text) + srt_block(2, 1.5, text))
        samples = read_srt(path).samples
        assert [s.time_s for s in samples] == [0.0, 1.5], name
        assert (samples[1].lat, samples[1].lon, samples[1].alt_m) == (47.5, 8.5, 50.0), name


def test_bad_srt_line_exits_2_naming_file_and_line_and_leaves_no_output(tmp_path, capsys):
    video = make_video(tmp_path / "v.avi")
    srt = tmp_path / "bad.SRT"
    srt.write_text(srt_block(1, 0.0, "[latitude: 52.0] [longitude: -1.0]")
                   + srt_block(2, 0.5, "[latitude: abc] [longitude: -1.0]"))
    code, out, err = run(["video", video, tmp_path / "f", "--srt", srt, "-q"], capsys)
    assert code == 2 and out == ""
    assert "bad.SRT line 7: latitude 'abc' is not a number" in err and len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.SRT", "v.avi"]


def test_csv_telemetry_is_interpolated_with_heading_across_north(tmp_path, capsys):
    video = make_video(tmp_path / "v.avi", frames=5, fps=4.0)
    log = tmp_path / "log.csv"
    log.write_text("time_s,lat,lon,alt_m,heading_deg,pitch_deg\n0,10.0,20.0,50,359,0\n1,10.1,20.2,60,1,10\n")
    code, _, err = run(["video", video, tmp_path / "f", "--telemetry", log, "-q"], capsys)
    assert code == 0, err
    rows = Flight.open(tmp_path / "f").telemetry
    assert [r.time_s for r in rows] == pytest.approx([0.0, 0.25, 0.5, 0.75, 1.0])
    assert rows[2].lat == pytest.approx(10.05) and rows[2].alt_m == pytest.approx(55.0)
    assert [r.heading_deg for r in rows] == pytest.approx([359.0, 359.5, 0.0, 0.5, 1.0])
    assert rows[1].pitch_deg == pytest.approx(2.5) and rows[1].roll_deg is None  # no roll column


def test_resampling_leaves_times_outside_or_beside_a_gap_empty():
    samples = [TelemetryRow(0, 0.0, 1.0, 2.0), TelemetryRow(1, 1.0), TelemetryRow(2, 2.0, 3.0, 4.0)]
    rows = resample(samples, [-0.5, 0.0, 0.5, 2.0, 2.5])
    assert [r.lat for r in rows] == [None, 1.0, None, 3.0, None]


def test_csv_telemetry_with_a_missing_column_or_bad_value_exits_2(tmp_path, capsys):
    video = make_video(tmp_path / "v.avi", frames=2)
    log = tmp_path / "log.csv"
    log.write_text("time_s,lat,lon,alt_m\n0,1,2,3\n")
    code, _, err = run(["video", video, tmp_path / "f", "--telemetry", log, "-q"], capsys)
    assert code == 2 and "log.csv line 1: missing column(s) heading_deg" in err
    log.write_text("time_s,lat,lon,alt_m,heading_deg\n0,1,2,3,4\n1,1,x,3,4\n")
    code, _, err = run(["video", video, tmp_path / "f", "--telemetry", log, "-q"], capsys)
    assert code == 2 and "log.csv line 3: lon 'x' is not a number" in err
    assert not (tmp_path / "f").exists()


def test_csv_telemetry_reads_a_bom_short_rows_and_extra_columns(tmp_path):
    log = tmp_path / "log.csv"
    log.write_text("\ufefftime_s,lat,lon,alt_m,heading_deg,roll_deg,note\n0,10,20,50,359,,a\n1,10.1,20.2\n",
                   encoding="utf-8")
    telemetry = read_telemetry_csv(log)
    assert telemetry.source == "csv:log.csv" and telemetry.warnings == ()
    first, second = telemetry.samples
    assert (first.frame, first.heading_deg, first.roll_deg, first.pitch_deg) == (0, 359.0, None, None)
    assert (second.frame, second.time_s, second.lon, second.alt_m) == (1, 1.0, 20.2, None)
    log.write_text("time_s,lat,lon,alt_m,heading_deg\n ,1,2,3,4\n")
    with pytest.raises(TelemetryError, match=r"log\.csv line 2: empty time_s$"):
        read_telemetry_csv(log)
    log.write_text("time_s,lat,lon,alt_m,heading_deg\n")
    with pytest.raises(TelemetryError, match=r"log\.csv: no telemetry rows$"):
        read_telemetry_csv(log)
    with pytest.raises(InputError, match=r"nope\.csv: cannot be read"):
        read_telemetry_csv(tmp_path / "nope.csv")


def test_existing_output_is_refused_without_overwrite(tmp_path, capsys):
    video = make_video(tmp_path / "v.avi", frames=3)
    (tmp_path / "f").mkdir()
    (tmp_path / "f" / "keep.txt").write_text("mine")
    code, _, err = run(["video", video, tmp_path / "f", "-q"], capsys)
    assert code == 2 and "--overwrite" in err and (tmp_path / "f" / "keep.txt").exists()
    code, out, _ = run(["video", video, tmp_path / "f", "-q", "--overwrite", "--json"], capsys)
    assert code == 0 and not (tmp_path / "f" / "keep.txt").exists()
    assert summary_of(out)["frames"] == 3 and any("no telemetry" in w for w in summary_of(out)["warnings"])


# -- parameter files ----------------------------------------------------------------------

def test_params_folder_maps_gps_height_rotation_and_names_bad_lines(tmp_path, capsys):
    (tmp_path / "images").mkdir()
    (tmp_path / "params").mkdir()
    for stem in ("000001", "000002"):
        cv2.imwrite(str(tmp_path / "images" / f"{stem}.jpg"), np.zeros((30, 40, 3), np.uint8))
    (tmp_path / "params" / "000001.txt").write_text("GPS = 40.5,-83.25\nheight = 92\nrotation = 365\n")
    (tmp_path / "params" / "000000.txt").write_text("GPS = 40.5,-83.25\n")
    code, out, err = run(["params", tmp_path, tmp_path / "f", "--json", "-q"], capsys)
    assert code == 0, err
    rows = Flight.open(tmp_path / "f").telemetry
    assert (rows[0].lat, rows[0].lon, rows[0].alt_m, rows[0].heading_deg) == (40.5, -83.25, 92.0, 5.0)
    assert rows[1].lat is None and summary_of(out)["with_gps"] == 1
    assert len(summary_of(out)["warnings"]) == 3  # orphan params, image without params, no GPS
    (tmp_path / "params" / "000002.txt").write_text("GPS = 40.5,-83.25\nheight = ninety\n")
    code, _, err = run(["params", tmp_path, tmp_path / "g", "-q"], capsys)
    assert code == 2 and "000002.txt line 2: height 'ninety' is not a number" in err


# -- the real data ------------------------------------------------------------------------

@pytest.mark.skipif(not (REAL / "ilkeston").is_dir(), reason="shared/data/real/ilkeston is not present")
def test_real_ilkeston_photos_import_with_metadata_positions(tmp_path, capsys):
    code, out, err = run(["photos", REAL / "ilkeston", tmp_path / "f", "--max-width", "800", "--json", "-q"], capsys)
    assert code == 0, err
    flight = Flight.open(tmp_path / "f")
    assert len(flight.telemetry) == 20 and summary_of(out)["with_gps"] == 20
    assert (flight.camera.width, flight.camera.height) == (800, 450)
    by_file = {row["file"]: row for row in read_csv(REAL / "ilkeston" / "metadata.csv")}
    for entry, row in zip(flight.meta["frames"], flight.telemetry):
        meta = by_file[entry["file"]]
        assert row.lat == pytest.approx(float(meta["lat"]), abs=1e-6)
        assert row.lon == pytest.approx(float(meta["lon"]), abs=1e-6)
        assert row.alt_m == pytest.approx(float(meta["rel_alt"]), abs=1e-3)
        assert row.heading_deg == pytest.approx(float(meta["flight_yaw"]) % 360.0, abs=1e-3)
    assert [r.time_s for r in flight.telemetry] == sorted(r.time_s for r in flight.telemetry)
    assert "attitude is not recorded" in flight.notes and "gimbal" in flight.notes


@pytest.mark.skipif(not (REAL / "uas-columbus").is_dir(), reason="shared/data/real/uas-columbus is not present")
def test_real_uas_columbus_params_import(tmp_path, capsys):
    code, out, err = run(["params", REAL / "uas-columbus", tmp_path / "f", "--json", "-q"], capsys)
    assert code == 0, err
    flight = Flight.open(tmp_path / "f")
    assert len(flight.telemetry) == 19 and flight.meta["frames"][0]["file"] == "001001.jpg"
    first = flight.telemetry[0]
    assert (first.lat, first.lon) == pytest.approx((40.01384017411473, -83.00588068689791), abs=1e-7)
    assert (first.alt_m, first.heading_deg) == (92.0, 75.0)
    assert "Missing" in flight.notes and any("001000" in w for w in summary_of(out)["warnings"])


def test_the_public_names_stay_importable_from_the_package():
    import keyregion.importers as importers
    for name in ("import_photos", "import_video", "import_params", "read_srt", "read_telemetry_csv", "resample",
                 "read_photo", "read_params", "xmp_values", "photo_camera", "photo_attitude", "lens_camera",
                 "scaled_camera", "camera_attitude", "FrameWriter", "ImportSummary", "Telemetry", "TelemetryError",
                 "Photo", "DEFAULT_HFOV_DEG", "SENSOR_WIDTH_MM", "CSV_COLUMNS", "CSV_OPTIONAL", "HEIGHT_TAGS",
                 "track_headings"):
        assert name in importers.__all__ and hasattr(importers, name), name
    assert issubclass(importers.TelemetryError, InputError)


def test_input_errors_are_input_errors():
    with pytest.raises(InputError, match="not a folder"):
        import_photos("/nonexistent/folder", "/tmp/never")
