"""Shared fixtures: where the shared data lives, and a tiny exported model for pipeline tests."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
#: ../shared beside the checkout (developers and CI); PROSIP_SHARED_DIR points elsewhere (a clone in /tmp).
SHARED_DIR = Path(os.environ.get("PROSIP_SHARED_DIR") or REPO_ROOT.parent / "shared")
CMU_DIR = SHARED_DIR / "data" / "cmu"


@pytest.fixture(autouse=True)
def _root_logger_as_it_was():
    """A command run in-process (`main([...])`) points the root logger at this test's captured stderr
    (`logging.basicConfig`); once the test's capture is closed, a later record (from a thread still winding
    down) would hit a closed stream and print a logging error into another test's output. Put back the
    handlers and level the test found (pytest's own capture handlers come and go by themselves)."""
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for handler in list(root.handlers):
        if handler not in handlers and not type(handler).__module__.startswith("_pytest"):
            root.removeHandler(handler)
            handler.close()
    for handler in handlers:
        if handler not in root.handlers and not type(handler).__module__.startswith("_pytest"):
            root.addHandler(handler)
    root.setLevel(level)


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def cmu_dir() -> Path:
    """The real CMU subset (../shared/data/cmu), present for developers and in CI."""
    assert (CMU_DIR / "index.tsv").is_file(), f"shared CMU data not found at {CMU_DIR} (set PROSIP_SHARED_DIR)"
    return CMU_DIR


@pytest.fixture(scope="session")
def tiny_model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny ProSIP model with seeded random weights, exported with its contract (the deploy graph)."""
    from prosip.models.export import build_tiny_onnx

    path = tmp_path_factory.mktemp("model") / "tiny.onnx"
    build_tiny_onnx(path, layout="prosip60", seed=0)
    return path


@pytest.fixture(scope="session")
def tiny_stream_model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same kind of tiny model, sensor-anchored with a filtered anchor, exported as the streaming graph."""
    from prosip.models.export import build_tiny_onnx

    path = tmp_path_factory.mktemp("model") / "tiny_stream.onnx"
    build_tiny_onnx(path, layout="prosip60", seed=0, graph="stream", anchor_sensors=True, anchor_smoothing=2)
    return path
