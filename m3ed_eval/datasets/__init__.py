"""Data sources that yield `Scan`s: M3ED HDF5 files, ROS bags, pcaps and KITTI folders, behind one `open_dataset`.

Every source has the same interface, `ScanSource` (source.py): iterate for Scans, `len()`,
`.info`, `.skipped`, `.name`, `input_files()`, `describe()`.
"""

from __future__ import annotations

from pathlib import Path

from ..config import RunConfig, option_specs
from ..errors import InputError
from .kitti import is_kitti_folder
from .scan import Scan
from .source import ScanSource

__all__ = ["Scan", "ScanSource", "open_dataset", "is_rosbag", "is_capture"]

# options of the pcap reader only (refused elsewhere when given), and the bag options it takes too
PCAP_ONLY_OPTIONS = {"lidar_port": "--lidar-port"}
PCAP_ALSO_OPTIONS = ("metadata_path", "extrinsic")
CAPTURE_SUFFIXES = (".pcap", ".pcapng", ".cap")


def _bag_only_options() -> dict[str, str]:
    """Reader keyword -> command-line option, for the options config.py marks bag=True.

    Each option's reader keyword is where RunConfig.dataset_options passes it (metadata goes to
    metadata_path): a config whose bag options hold their own names shows it.
    """
    names = [spec.name for spec in option_specs() if spec.bag]
    passed = RunConfig.from_options(**{name: name for name in names}).dataset_options()
    keyword = {value: key for key, value in passed.items() if value in names}
    return {keyword[name]: name.replace("_", "-") for name in names}


BAG_ONLY_OPTIONS = _bag_only_options()


def is_rosbag(path: str | Path) -> bool:
    """A ROS 1 `.bag` file, a ROS 2 bag folder (metadata.yaml) or a single `.mcap`/`.db3` file."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").exists()
    return p.suffix in {".bag", ".mcap", ".db3"}


def _unknown_folder(p: Path) -> str:
    """What a folder that is no recording would need to be one (a folder of bag files without their index)."""
    bag_files = sorted(f.name for f in p.iterdir() if f.suffix in (".db3", ".mcap"))[:3]
    if bag_files:
        return (
            f"{p}: a folder of ROS 2 bag files ({', '.join(bag_files)}) without metadata.yaml; restore it, "
            "or pass one .db3 / .mcap file"
        )
    return (
        f"{p}: a folder, but neither a ROS 2 bag (metadata.yaml) nor a KITTI scan folder (velodyne/, times.txt); "
        "expected a recording or an M3ED <seq>_data.h5 file"
    )


def is_capture(path: str | Path) -> bool:
    """A packet capture: a .pcap / .pcapng file, or any regular file opening with a pcap or pcapng magic number."""
    from .pcap import capture_kind

    p = Path(path)
    if p.suffix.lower() in CAPTURE_SUFFIXES:
        return True
    if not p.is_file():
        return False
    try:
        with open(p, "rb") as fh:
            return capture_kind(fh.read(4)) is not None
    except OSError:
        return False


def _refuse_pcap_only(p: Path, options: dict) -> None:
    given = sorted(flag for key, flag in PCAP_ONLY_OPTIONS.items() if options.pop(key, None) is not None)
    if given:
        raise InputError(f"{p}: {', '.join(given)} only apply to pcap captures")


def _refuse_bag_options(path: Path, options: dict, keep: tuple, what: str) -> None:
    """InputError for bag-only options given for another source (except `keep`); the rest removed."""
    bag_only = {k for k in BAG_ONLY_OPTIONS if options.get(k) is not None and k not in keep}
    if bag_only:
        flags = ", ".join(sorted("--" + BAG_ONLY_OPTIONS[k] for k in bag_only))
        readers = "ROS bags and pcaps" if bag_only & set(PCAP_ALSO_OPTIONS) else "ROS bags"
        raise InputError(f"{path}: {flags} only apply to {readers} ({what})")
    for k in BAG_ONLY_OPTIONS:
        if k not in keep:
            options.pop(k, None)


def open_dataset(path: str | Path, **options) -> ScanSource:
    """Open `path` with the reader its kind calls for; `options` are the reader's keywords.

    M3ED readers take pose_path, deskew, start, stop, step; bag readers also take lidar_topic,
    pose_topic, world_frame, extrinsic, metadata_path; pcap readers metadata_path, extrinsic and
    lidar_port; KITTI folders (kitti.is_kitti_folder) pose_path, extrinsic, start, stop, step.
    Options a reader does not know are an InputError.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file or directory")
    if is_capture(p):
        from .pcap import PcapDataset

        return PcapDataset(p, **options)
    _refuse_pcap_only(p, options)
    if p.suffix.lower() == ".osf":
        from .pcap.osf import OsfDataset

        if options.pop("metadata_path", None) is not None:
            raise InputError(f"{p}: --metadata does not apply to OSF files (they carry their own metadata)")
        return OsfDataset(p, **options)
    if is_rosbag(p):
        from .rosbag import RosbagDataset

        return RosbagDataset(p, **options)
    if is_kitti_folder(p):
        from .kitti import NOT_A_BAG, KittiFolderDataset

        _refuse_bag_options(p, options, keep=("extrinsic",), what=NOT_A_BAG)
        return KittiFolderDataset(p, **options)
    if p.is_dir():
        raise InputError(_unknown_folder(p))
    _refuse_bag_options(p, options, keep=(), what="M3ED files carry their own metadata and topics")
    from .m3ed import M3EDDataset

    return M3EDDataset(p, **options)
