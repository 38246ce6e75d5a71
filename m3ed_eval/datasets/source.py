"""What every scan source is: the `ScanSource` protocol, and the helpers the readers share.

A source yields `Scan`s in order, knows its length before iterating, carries the sensor
description (`info`: a SensorInfo, or None for point clouds), counts what it skipped by reason
(`skipped`, reset at the start of every iteration), names its input files (for config.json)
and describes itself for `apgame-eval info`: describe() gives plain JSON values (times in us
as ints, counts as ints, rates and durations as floats, nested dicts), which `info --json`
prints as they are and `info` formats for reading (cli._echo_description).
"""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import Protocol, runtime_checkable

from ..errors import InputError
from .scan import Scan

__all__ = [
    "ScanSource",
    "SkipCounter",
    "check_regular_file",
    "read_bounded_text",
    "sensor_description",
    "time_range_us",
    "CLOCK_TOLERANCE_US",
]

# Packet column times further than this (us) from the sweep's own time (M3ED: [ts_start, ts_end];
# bags: the receive time of its first packet) are on another clock; also the slack allowed when
# a sweep's column times are checked against [ts_start, ts_end].
CLOCK_TOLERANCE_US = 1_000_000.0


@runtime_checkable
class ScanSource(Protocol):
    """The interface the pipeline relies on; M3EDDataset and RosbagDataset satisfy it."""

    name: str
    info: object
    skipped: dict[str, int]

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[Scan]: ...

    def input_files(self) -> list[Path]: ...

    def describe(self) -> dict: ...


class SkipCounter:
    """`skipped` (reason -> count) and `_skip(reason)`, for readers."""

    skipped: dict[str, int]

    def _skip(self, reason: str) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1


def check_regular_file(path: Path, what: str) -> None:
    """InputError unless `path` (symbolic links followed) is a regular file, checked before it is opened:
    opening a FIFO blocks until someone writes to it, and a device or socket is no recording."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise InputError(f"{path}: no such file ({what})") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc.strerror}; expected {what})") from None
    if not stat.S_ISREG(mode):
        kind = "a folder" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else "a device or socket"
        raise InputError(f"{path}: {kind}, not a regular file (expected {what})")


def read_bounded_text(path: Path, what: str, max_bytes: int) -> str:
    """The UTF-8 text of a small input file (`what` it is, for messages): a regular file under
    `max_bytes`; InputError naming the file otherwise (an M3ED file's metadata is held to the same)."""
    check_regular_file(path, what)  # a FIFO would block
    if path.stat().st_size > max_bytes:
        raise InputError(f"{path}: {what} over {max_bytes} bytes")
    raw = path.read_bytes()
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: {what} is not UTF-8 text (byte {exc.start})") from None


def sensor_description(info) -> str:
    """`OS-1-64 (serial 992100000001, firmware v2.1.2)`: the sensor line of `info`."""
    return f"{info.prod_line or 'Ouster'} (serial {info.serial}, firmware {info.firmware or 'unknown'})"


def time_range_us(first_us, last_us) -> dict:
    """{"first": .., "last": ..} in whole us (nearest), as describe() gives a time range."""
    return {"first": int(round(float(first_us))), "last": int(round(float(last_us)))}
