"""Shared fixtures: small synthetic M3ED sequences made on the fly in temporary folders.

`synth_sequence` is one session-wide 1024x10 sequence; `make_synth` makes custom ones.
"""
from __future__ import annotations

import pytest

from m3ed_eval.datasets.synth import synthesize

SESSION_SCANS = 20


@pytest.fixture(scope="session")
def synth_sequence(tmp_path_factory):
    """(data_path, pose_path) of a 20-scan 1024x10 OS1-64 LEGACY town sequence, seed 0."""
    out = tmp_path_factory.mktemp("synth_sequence")
    return synthesize(out / "town", scans=SESSION_SCANS, mode="1024x10", profile="LEGACY", seed=0, scene="town")


@pytest.fixture
def make_synth():
    """make_synth(tmp_path, name="seq", **synthesize_options) -> (data_path, pose_path)."""

    def make(tmp_path, name: str = "seq", **options):
        options.setdefault("scans", 5)
        return synthesize(tmp_path / name, **options)

    return make
