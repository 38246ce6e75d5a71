"""apgame-eval: offline evaluation of expected vs realized LiDAR information gain.

Replays recorded drives (M3ED first), builds an occupancy map and scores gain estimators.
The Python API (docs/api.md): `evaluate`, `load_run` and `RunResult`, loaded when first used.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("apgame-eval")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.1.0"

# name -> module: imported on first use, so that `import m3ed_eval` (and the CLI's start) stays light
_API = {"evaluate": "api", "load_run": "outputs.read", "RunResult": "outputs.read"}
__all__ = ["RunResult", "__version__", "evaluate", "load_run"]


def __getattr__(name: str):
    if name in _API:
        from importlib import import_module

        return getattr(import_module(f".{_API[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_API))
