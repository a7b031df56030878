"""A fresh clone on any machine: no path of one particular machine in the repo, a warning-free build."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: An absolute path into a home, a work or a system folder of some machine ("/tmp/x" in an example is fine).
MACHINE_PATH = re.compile(r"(?<![\w.~:/])/(?:work|home|Users|root|opt|mnt|srv|scratch)/[\w.-]|[A-Z]:\\Users\\")


def _tracked_files() -> list[Path]:
    try:
        names = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True,
                               timeout=30).stdout.decode().split("\0")
    except (OSError, subprocess.CalledProcessError):  # not a git checkout (an sdist): every file
        return [p for p in REPO.rglob("*") if p.is_file() and ".venv" not in p.parts and ".git" not in p.parts]
    return [REPO / n for n in names if n]


def test_no_absolute_machine_paths_in_the_repo():
    offenders = []
    for path in _tracked_files():
        try:
            text = path.read_text(encoding="utf-8")
        except (UnicodeDecodeError, OSError):
            continue  # binary files (models, images, recordings)
        for lineno, line in enumerate(text.splitlines(), 1):
            if MACHINE_PATH.search(line):
                offenders.append(f"{path.relative_to(REPO)}:{lineno}: {line.strip()[:100]}")
    assert not offenders, "absolute paths of one machine:\n" + "\n".join(offenders)


def test_every_folder_of_package_data_is_a_listed_package():
    """setuptools warns ("Package ... is absent from the `packages` configuration") otherwise."""
    config = tomllib.loads((REPO / "pyproject.toml").read_text())
    tool = config["tool"]["setuptools"]
    packages, package_dir = set(tool["packages"]), tool["package-dir"]
    for package, patterns in tool["package-data"].items():
        root = REPO / package_dir[package]
        for pattern in patterns:
            for file in root.glob(pattern):
                sub = file.parent.relative_to(root).parts
                assert ".".join((package, *sub)) in packages, f"{file.relative_to(REPO)}: folder not in packages"
    assert isinstance(config["project"]["license"], str), "project.license as a table is deprecated (use SPDX)"


def test_build_is_free_of_setuptools_warnings(tmp_path):
    """The build `make` runs (an editable wheel through setuptools' PEP 517 hooks), warnings visible."""
    setuptools = pytest.importorskip("setuptools")
    major = int(setuptools.__version__.split(".")[0])
    required = tomllib.loads((REPO / "pyproject.toml").read_text())["build-system"]["requires"]
    if major < 77:
        pytest.skip(f"setuptools {setuptools.__version__} here; the build requires {required}")
    makefile = (REPO / "Makefile").read_text()
    quiet = re.search(r"^EDITABLE_QUIET := PYTHONWARNINGS='([^']*)'", makefile, re.M)
    assert quiet is not None, "the Makefile's install line no longer names its one hidden notice"
    code = f"from setuptools import build_meta; build_meta.build_editable({str(tmp_path)!r})"
    env = dict(os.environ, PYTHONWARNINGS=quiet.group(1))
    done = subprocess.run([sys.executable, "-W", "always", "-c", code], cwd=REPO, capture_output=True, text=True,
                          env=env, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    noise = [line for line in (done.stdout + done.stderr).splitlines() if re.search(r"warn|deprecat", line, re.I)]
    assert not noise, "\n".join(noise)
    assert list(tmp_path.glob("prosip-*.whl"))
