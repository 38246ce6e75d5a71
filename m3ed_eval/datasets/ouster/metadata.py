"""Ouster sensor metadata: the SensorInfo of one sensor, parsed from its JSON or made for a plausible OS1.

Parsing checks every field it uses and turns bad or hostile metadata into one InputError naming the file.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field

import numpy as np

from ...errors import InputError
from .packets import CHANNEL_LAYOUTS, layout_for

# lidar_mode -> (columns per frame, rotation frequency Hz)
LIDAR_MODES = {
    "512x10": (512, 10),
    "512x20": (512, 20),
    "1024x10": (1024, 10),
    "1024x20": (1024, 20),
    "2048x10": (2048, 10),
    "4096x5": (4096, 5),
}
PROFILES = tuple(CHANNEL_LAYOUTS)

# Defaults of Appendix A for old reduced metadata (beam angles and lidar_mode only).
OS1_BEAM_ORIGIN_MM = 12.163
OS1_LIDAR_TO_SENSOR = ((-1.0, 0.0, 0.0, 0.0), (0.0, -1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 36.18), (0.0, 0.0, 0.0, 1.0))
# ouster-sdk fills a missing data_format with this 4-beam shift pattern at 1024 columns, scaled by W/1024.
OS1_SHIFT_PATTERN_1024 = (18, 12, 6, 0)
# Nominal OS1 4-beam azimuth stagger (degrees) used by make_metadata.
OS1_AZIMUTH_PATTERN_DEG = (3.164, 1.055, -1.055, -3.164)
OS1_ALTITUDE_HALF_SPREAD_DEG = 16.611
OS1_IMU_TO_SENSOR = [1, 0, 0, 6.253, 0, 1, 0, -11.775, 0, 0, 1, 7.645, 0, 0, 0, 1]
# Limits on metadata documents (real ones: ~20 KB, nesting depth 3, integers of at most 12 digits):
# deeper nesting, longer integers or larger texts are bad input, never a RecursionError or a
# 4300-digit int conversion.
MAX_METADATA_BYTES = 16 << 20
MAX_JSON_DEPTH = 64
MAX_JSON_INT_DIGITS = 40
# |R^T R - I|, |det R - 1| and |last row - (0, 0, 0, 1)| of lidar_to_sensor_transform
RIGID_TOL = 1e-4
# the offsets between an Ouster's frames (lidar to sensor, beam origin to lidar) are tens of mm; 10 m
# is far beyond any sensor, and keeps every point inside the map's key range
MAX_FRAME_OFFSET_MM = 10_000.0


@dataclass(frozen=True, eq=False)
class SensorInfo:
    """What one Ouster sensor's metadata says about its scans and packets.

    Angles in degrees; `lidar_to_sensor_transform` and `beam_to_lidar_transform` are 4x4 with
    translations in mm; `column_window` is (start, end), both inclusive. Two SensorInfos are
    equal when every field except `raw` (the parsed JSON dict) is equal.
    """

    w: int
    h: int
    mode: str
    frequency_hz: int
    profile: str
    columns_per_packet: int
    beam_altitude_angles: np.ndarray
    beam_azimuth_angles: np.ndarray
    lidar_origin_to_beam_origin_mm: float
    lidar_to_sensor_transform: np.ndarray
    beam_to_lidar_transform: np.ndarray
    pixel_shift_by_row: np.ndarray
    column_window: tuple[int, int]
    prod_line: str = ""
    serial: int = 0
    firmware: str = ""
    init_id: int = 0
    raw: dict = field(default_factory=dict, repr=False)
    # init=False: dataclasses.replace() gives the copy a fresh cache, never the original's LUT
    _cache: dict = field(default_factory=dict, repr=False, init=False)

    @property
    def packets_per_frame(self) -> int:
        return self.w // self.columns_per_packet

    @property
    def packet_size(self) -> int:
        """Bytes of one lidar packet (without M3ED's trailing byte)."""
        return layout_for(self).packet_size

    def key(self) -> tuple:
        """Every field except raw, as a hashable tuple (arrays as tuples of Python numbers)."""
        return (
            self.w,
            self.h,
            self.mode,
            self.frequency_hz,
            self.profile,
            self.columns_per_packet,
            tuple(self.beam_altitude_angles.tolist()),
            tuple(self.beam_azimuth_angles.tolist()),
            self.lidar_origin_to_beam_origin_mm,
            tuple(self.lidar_to_sensor_transform.ravel().tolist()),
            tuple(self.beam_to_lidar_transform.ravel().tolist()),
            tuple(self.pixel_shift_by_row.tolist()),
            tuple(self.column_window),
            self.prod_line,
            self.serial,
            self.firmware,
            self.init_id,
        )

    def __eq__(self, other):
        if not isinstance(other, SensorInfo):
            return NotImplemented
        return self.key() == other.key()

    def __hash__(self):
        return hash(self.key())

    def to_dict_flat(self) -> dict:
        """The flat firmware-2.x metadata document of this sensor."""
        return {
            "beam_altitude_angles": self.beam_altitude_angles.tolist(),
            "beam_azimuth_angles": self.beam_azimuth_angles.tolist(),
            "beam_to_lidar_transform": self.beam_to_lidar_transform.ravel().tolist(),
            "build_rev": self.firmware,
            "data_format": {
                "column_window": list(self.column_window),
                "columns_per_frame": self.w,
                "columns_per_packet": self.columns_per_packet,
                "pixel_shift_by_row": self.pixel_shift_by_row.tolist(),
                "pixels_per_column": self.h,
                "udp_profile_lidar": self.profile,
            },
            "initialization_id": self.init_id,
            "lidar_mode": self.mode,
            "lidar_origin_to_beam_origin_mm": self.lidar_origin_to_beam_origin_mm,
            "lidar_to_sensor_transform": self.lidar_to_sensor_transform.ravel().tolist(),
            "prod_line": self.prod_line,
            "prod_sn": str(self.serial),
        }

    def to_json_flat(self) -> str:
        """Flat firmware-2.x metadata text that parses back to an equal SensorInfo."""
        return json.dumps(self.to_dict_flat(), indent=2)


def _number_list(value, what: str, source: str, n: int | None = None, why: str = "") -> np.ndarray:
    """`value` as a 1-D float64 array of finite numbers (`n` of them, when given, for the reason `why`)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{source}: Ouster metadata field {what} must be a list of numbers") from None
    if arr.ndim != 1 or (n is not None and arr.size != n) or not np.all(np.isfinite(arr)):
        want = f"{n} finite numbers" if n is not None else "a list of finite numbers"
        want += f" ({why})" if why else ""
        raise InputError(f"{source}: Ouster metadata field {what} must be {want}, got {value!r:.80}")
    return arr


def _transform(value, what: str, source: str) -> np.ndarray:
    try:
        flat = np.ravel(np.asarray(value, dtype=object)).tolist()
    except (TypeError, ValueError):  # ragged nesting
        flat = None
    return _number_list(flat, what, source, 16).reshape(4, 4)


def _check_rigid(T: np.ndarray, what: str, source: str) -> None:
    """InputError unless T is a rigid transform (rotation, translation, last row 0 0 0 1)."""
    R = T[:3, :3]
    ortho = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    bottom = float(np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max())
    if ortho > RIGID_TOL or abs(det - 1.0) > RIGID_TOL or bottom > RIGID_TOL:
        raise InputError(
            f"{source}: Ouster metadata {what} is not a rigid transform (|R^T R - I| = {ortho:.2g}, "
            f"det R = {det:.6g}, last row {T[3].tolist()})"
        )


def _check_offset(offset_mm: np.ndarray, what: str, source: str) -> None:
    """InputError unless every component of an offset between the sensor's frames is within MAX_FRAME_OFFSET_MM."""
    if float(np.abs(offset_mm).max()) > MAX_FRAME_OFFSET_MM:
        raise InputError(
            f"{source}: Ouster metadata {what} is {offset_mm.tolist()} mm; expected offsets of at most "
            f"{MAX_FRAME_OFFSET_MM:.0f} mm between the sensor's frames"
        )


def _bounded_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_JSON_INT_DIGITS:
        raise _JsonLimit(f"an integer of {len(text.lstrip('-'))} digits (at most {MAX_JSON_INT_DIGITS})")
    return int(text)


class _JsonLimit(ValueError):
    pass


_STRING_OR_BRACKET = re.compile(r'"(?:[^"\\]|\\.)*"|[\[\]{}]')


def _json_depth(text: str) -> int:
    """The deepest nesting of [ and { outside strings (a bound check before json.loads)."""
    depth = deepest = 0
    for m in _STRING_OR_BRACKET.finditer(text):
        c = m.group()
        if c in "[{":
            depth += 1
            deepest = max(deepest, depth)
            if deepest > MAX_JSON_DEPTH:
                break
        elif c in "]}":
            depth -= 1
    return deepest


def _load_json(text, source: str):
    if isinstance(text, str) and len(text) > MAX_METADATA_BYTES:
        raise InputError(f"{source}: Ouster metadata of {len(text)} characters (at most {MAX_METADATA_BYTES})")
    if isinstance(text, str) and _json_depth(text) > MAX_JSON_DEPTH:
        raise InputError(f"{source}: Ouster metadata nests deeper than {MAX_JSON_DEPTH} levels")
    try:
        return json.loads(text, parse_int=_bounded_int)
    except _JsonLimit as exc:
        raise InputError(f"{source}: Ouster metadata holds {exc}") from None
    except (json.JSONDecodeError, TypeError, ValueError, RecursionError) as exc:
        raise InputError(f"{source}: Ouster metadata is not valid JSON ({str(exc)[:120]})") from None


def _int_field(value, what: str, source: str) -> int:
    try:
        out = int(value)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{source}: Ouster metadata field {what} must be an integer, got {value!r:.40}") from None
    if out != value and not isinstance(value, str):
        raise InputError(f"{source}: Ouster metadata field {what} must be an integer, got {value!r:.40}")
    return out


def default_pixel_shift(h: int, w: int) -> np.ndarray:
    """The shift ouster-sdk assumes without a data_format: 18,12,6,0 per 4 beams at 1024 columns."""
    pattern = np.asarray(OS1_SHIFT_PATTERN_1024, dtype=np.int64) * w // 1024
    return np.resize(pattern, h)


def parse_metadata(text: str | bytes, source: str = "metadata") -> SensorInfo:
    """Parse Ouster sensor metadata JSON (flat firmware-2.x or nested) into a SensorInfo.

    Old reduced metadata (beam angles and lidar_mode only) takes the OS1 defaults: LEGACY, 16
    columns per packet, full column window, beam origin 12.163 mm, the OS1 lidar-to-sensor
    transform and ouster-sdk's default stagger (18, 12, 6, 0 per four beams, scaled by W/1024).
    Bad or incomplete metadata raises InputError naming `source`, and only InputError: that
    includes JSON nested deeper than MAX_JSON_DEPTH, integers longer than MAX_JSON_INT_DIGITS,
    texts over MAX_METADATA_BYTES and a lidar_to_sensor_transform that is not rigid.
    """
    if isinstance(text, np.ndarray) and text.size == 1:  # an h5py scalar or 1-element string dataset
        text = text.reshape(()).item()
    if isinstance(text, (bytes, bytearray, np.bytes_)):
        try:
            text = bytes(text).decode("utf-8")
        except UnicodeDecodeError:
            raise InputError(f"{source}: Ouster metadata is not UTF-8 text") from None
    if not isinstance(text, str):
        raise InputError(f"{source}: Ouster metadata must be JSON text, got {type(text).__name__}")
    doc = _load_json(text, source)
    try:
        return _parse_document(doc, source)
    except (TypeError, ValueError, OverflowError, KeyError, AttributeError, IndexError) as exc:
        # a field of a type the checks above did not foresee: still bad input, named
        raise InputError(f"{source}: malformed Ouster metadata ({type(exc).__name__}: {str(exc)[:120]})") from None


def _parse_document(doc, source: str) -> SensorInfo:
    if not isinstance(doc, dict):
        raise InputError(f"{source}: Ouster metadata must be a JSON object, got {type(doc).__name__}")

    def section(name: str) -> dict:
        sec = doc.get(name) or {}
        if not isinstance(sec, dict):
            raise InputError(f"{source}: Ouster metadata field {name} must be an object")
        return sec

    nested = "beam_intrinsics" in doc or "lidar_data_format" in doc or "config_params" in doc
    if nested:
        beams, lidar_intr = section("beam_intrinsics"), section("lidar_intrinsics")
        fmt, config, sensor = section("lidar_data_format"), section("config_params"), section("sensor_info")
    else:
        beams = lidar_intr = sensor = config = doc
        fmt = section("data_format")

    for name in ("beam_altitude_angles", "beam_azimuth_angles"):
        if name not in beams:
            raise InputError(f"{source}: Ouster metadata has no {name} (not Ouster sensor metadata?)")
    altitude = _number_list(beams["beam_altitude_angles"], "beam_altitude_angles", source)
    if altitude.size == 0:
        raise InputError(f"{source}: Ouster metadata beam_altitude_angles is empty")
    # the beam count: pixels_per_column where given (every per-beam list must match it), else the altitudes'
    h, per_beam = altitude.size, "one per beam_altitude_angles entry"
    if "pixels_per_column" in fmt:
        h = _int_field(fmt["pixels_per_column"], "pixels_per_column", source)
        per_beam = f"pixels_per_column is {h}"
        if altitude.size != h:
            raise InputError(
                f"{source}: Ouster metadata has {altitude.size} beam_altitude_angles but pixels_per_column {h}"
            )
    azimuth = _number_list(beams["beam_azimuth_angles"], "beam_azimuth_angles", source, h, per_beam)

    mode = config.get("lidar_mode", doc.get("lidar_mode"))
    if not isinstance(mode, str) or mode not in LIDAR_MODES:
        raise InputError(f"{source}: Ouster lidar_mode {mode!r} is not one of {', '.join(LIDAR_MODES)}")
    w, frequency_hz = LIDAR_MODES[mode]

    profile = fmt.get("udp_profile_lidar", config.get("udp_profile_lidar", "LEGACY"))
    if not isinstance(profile, str) or profile not in PROFILES:
        raise InputError(
            f"{source}: Ouster udp_profile_lidar {profile!r} is not supported (expected one of {', '.join(PROFILES)})"
        )

    if "columns_per_frame" in fmt and _int_field(fmt["columns_per_frame"], "columns_per_frame", source) != w:
        raise InputError(
            f"{source}: Ouster lidar_mode {mode} means {w} columns but columns_per_frame is {fmt['columns_per_frame']}"
        )
    columns_per_packet = _int_field(fmt.get("columns_per_packet", 16), "columns_per_packet", source)
    if columns_per_packet <= 0 or w % columns_per_packet:
        raise InputError(f"{source}: Ouster columns_per_packet {columns_per_packet} does not divide {w} columns")

    if "pixel_shift_by_row" in fmt:
        shift = _number_list(fmt["pixel_shift_by_row"], "pixel_shift_by_row", source, h, per_beam)
        if np.any(shift != np.round(shift)):
            raise InputError(f"{source}: Ouster pixel_shift_by_row must be integers")
        shift = shift.astype(np.int64)
    else:
        shift = default_pixel_shift(h, w)
    window = fmt.get("column_window", [0, w - 1])
    window_arr = _number_list(window, "column_window", source, 2)
    column_window = (int(window_arr[0]), int(window_arr[1]))
    if not all(0 <= c < w and c == v for c, v in zip(column_window, window_arr)):
        raise InputError(f"{source}: Ouster column_window {window!r} must be two column indices in [0, {w - 1}]")

    if "lidar_to_sensor_transform" in lidar_intr:
        lidar_to_sensor = _transform(lidar_intr["lidar_to_sensor_transform"], "lidar_to_sensor_transform", source)
    else:
        lidar_to_sensor = np.array(OS1_LIDAR_TO_SENSOR)
    _check_rigid(lidar_to_sensor, "lidar_to_sensor_transform", source)
    _check_offset(lidar_to_sensor[:3, 3], "lidar_to_sensor_transform's translation", source)
    if "beam_to_lidar_transform" in beams:
        beam_to_lidar = _transform(beams["beam_to_lidar_transform"], "beam_to_lidar_transform", source)
        _check_rigid(beam_to_lidar, "beam_to_lidar_transform", source)
        _check_offset(beam_to_lidar[:3, 3], "beam_to_lidar_transform's translation", source)
        n_default = float(beam_to_lidar[0, 3])
    else:
        n_default = OS1_BEAM_ORIGIN_MM
    value = beams.get("lidar_origin_to_beam_origin_mm", n_default)
    n_mm = float(_number_list([value], "lidar_origin_to_beam_origin_mm", source, 1)[0])
    _check_offset(np.array([n_mm]), "lidar_origin_to_beam_origin_mm", source)
    if "beam_to_lidar_transform" not in beams:
        beam_to_lidar = np.eye(4)
        beam_to_lidar[0, 3] = n_mm

    serial_text = str(sensor.get("prod_sn", "0")).strip()
    if not (serial_text.isascii() and serial_text.isdigit() and len(serial_text) <= MAX_JSON_INT_DIGITS):
        serial_text = "0"
    init_id = sensor.get("initialization_id", 0)
    return SensorInfo(
        w=w,
        h=h,
        mode=mode,
        frequency_hz=frequency_hz,
        profile=profile,
        columns_per_packet=columns_per_packet,
        beam_altitude_angles=altitude,
        beam_azimuth_angles=azimuth,
        lidar_origin_to_beam_origin_mm=n_mm,
        lidar_to_sensor_transform=lidar_to_sensor,
        beam_to_lidar_transform=beam_to_lidar,
        pixel_shift_by_row=shift,
        column_window=column_window,
        prod_line=str(sensor.get("prod_line", "")),
        serial=int(serial_text) if serial_text.isdigit() else 0,
        firmware=str(sensor.get("build_rev", "")),
        init_id=_int_field(init_id, "initialization_id", source),
        raw=doc,
    )


def make_metadata(
    mode: str = "1024x10",
    beams: int = 64,
    profile: str = "LEGACY",
    shape: str = "flat",
    prod_line: str | None = None,
    serial: int = 992100000001,
    init_id: int = 5431292,
) -> str:
    """Metadata text of a plausible OS1 with `beams` beams in `mode`, flat or nested `shape`.

    Altitudes spread about +-16.6 deg with small per-beam calibration offsets, azimuths in the
    OS1 4-beam stagger (+-3.164, +-1.055 deg) with small offsets; pixel_shift_by_row follows the
    nominal stagger at W columns. Beam offsets are seeded by `serial` so one serial is one sensor.
    prod_line defaults to OS-1-<beams>. ouster-sdk's SensorInfo accepts both shapes.
    """
    if mode not in LIDAR_MODES:
        raise ValueError(f"mode must be one of {', '.join(LIDAR_MODES)}, got {mode!r}")
    if profile not in PROFILES:
        raise ValueError(f"profile must be one of {', '.join(PROFILES)}, got {profile!r}")
    if shape not in ("flat", "nested"):
        raise ValueError(f"shape must be 'flat' or 'nested', got {shape!r}")
    if beams < 2:
        raise ValueError(f"beams must be at least 2, got {beams}")
    w, frequency_hz = LIDAR_MODES[mode]
    rng = np.random.default_rng(serial)
    spread = OS1_ALTITUDE_HALF_SPREAD_DEG
    altitude = np.linspace(spread, -spread, beams) + rng.uniform(-0.02, 0.02, beams)
    nominal_az = np.resize(np.asarray(OS1_AZIMUTH_PATTERN_DEG), beams)
    azimuth = nominal_az + rng.uniform(-0.01, 0.01, beams)
    shift = np.round((nominal_az - nominal_az.min()) * w / 360.0).astype(np.int64)
    info = SensorInfo(
        w=w,
        h=beams,
        mode=mode,
        frequency_hz=frequency_hz,
        profile=profile,
        columns_per_packet=16,
        beam_altitude_angles=np.round(altitude, 3),
        beam_azimuth_angles=np.round(azimuth, 3),
        lidar_origin_to_beam_origin_mm=OS1_BEAM_ORIGIN_MM,
        lidar_to_sensor_transform=np.array(OS1_LIDAR_TO_SENSOR),
        beam_to_lidar_transform=np.array([[1, 0, 0, OS1_BEAM_ORIGIN_MM], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]),
        pixel_shift_by_row=shift,
        column_window=(0, w - 1),
        prod_line=prod_line or f"OS-1-{beams}",
        serial=int(serial),
        firmware="v2.3.1" if profile != "LEGACY" else "v2.1.2",
        init_id=int(init_id),
    )
    flat = info.to_dict_flat()
    common = {
        "build_date": "2021-12-09T21:24:18Z",
        "image_rev": f"ousteros-image-prod-aries-{info.firmware}",
        "prod_pn": "840-102144-D",
        "status": "RUNNING",
    }
    if shape == "flat":
        flat.update(
            common,
            udp_port_lidar=7502,
            udp_port_imu=7503,
            json_calibration_version=4,
            imu_to_sensor_transform=OS1_IMU_TO_SENSOR,
        )
        return json.dumps(flat, indent=2)
    fmt = dict(flat["data_format"], fps=frequency_hz)
    doc = {
        "beam_intrinsics": {
            "beam_altitude_angles": flat["beam_altitude_angles"],
            "beam_azimuth_angles": flat["beam_azimuth_angles"],
            "beam_to_lidar_transform": flat["beam_to_lidar_transform"],
            "lidar_origin_to_beam_origin_mm": flat["lidar_origin_to_beam_origin_mm"],
        },
        # ouster-sdk rejects nested metadata without calibration_status (it may be empty).
        "calibration_status": {},
        "config_params": {
            "lidar_mode": mode,
            "udp_profile_lidar": profile,
            "udp_port_lidar": 7502,
            "udp_port_imu": 7503,
        },
        "imu_intrinsics": {"imu_to_sensor_transform": OS1_IMU_TO_SENSOR},
        "lidar_data_format": fmt,
        "lidar_intrinsics": {"lidar_to_sensor_transform": flat["lidar_to_sensor_transform"]},
        "sensor_info": dict(
            common,
            build_rev=info.firmware,
            initialization_id=info.init_id,
            prod_line=info.prod_line,
            prod_sn=str(info.serial),
        ),
    }
    return json.dumps(doc, indent=2)
