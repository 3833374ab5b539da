"""A non-editable install carries what the package reads at run time.

The humanoid (``assets/humanoid.xml``) and the default motion set (``assets/motions``) are read
by path at run time, so they must sit inside the package and be named in pyproject's
package-data: a wheel or ``pip install .`` copies only what those patterns match, and an asset
outside them would work in a checkout and be missing after an install.
"""

import importlib.util
import os
import shutil
import tomllib
import zipfile
from pathlib import Path

import pytest

import racon_warp
from racon_warp.character.skeleton import ASSET_PATH
from racon_warp.motion.registry import DEFAULT_MOTIONS

PACKAGE = Path(racon_warp.__file__).resolve().parent
ROOT = PACKAGE.parent


def _asset_files() -> list[Path]:
    return sorted(p.relative_to(PACKAGE) for p in (PACKAGE / "assets").rglob("*") if p.is_file())


def test_run_time_assets_live_in_the_package():
    assert ASSET_PATH.is_file() and ASSET_PATH.is_relative_to(PACKAGE)
    assert DEFAULT_MOTIONS.is_dir() and DEFAULT_MOTIONS.is_relative_to(PACKAGE)
    assert any(DEFAULT_MOTIONS.rglob("*.txt.gz")), "the default motion set holds no motion"


def test_package_data_names_every_asset():
    patterns = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["racon_warp"]
    shipped = {p.relative_to(PACKAGE) for pattern in patterns for p in PACKAGE.glob(pattern) if p.is_file()}
    missing = [str(p) for p in _asset_files() if p not in shipped]
    assert not missing, f"not matched by [tool.setuptools.package-data] in pyproject.toml: {missing}"


@pytest.mark.skipif(
    importlib.util.find_spec("setuptools") is None, reason="setuptools is not installed (the wheel build needs it)"
)
def test_the_wheel_holds_every_asset(tmp_path):
    from setuptools import build_meta

    # built from a copy: a build writes build/ and *.egg-info beside pyproject.toml
    src = tmp_path / "src"
    shutil.copytree(PACKAGE, src / "racon_warp", ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    cwd = os.getcwd()
    os.chdir(src)
    try:
        name = build_meta.build_wheel(str(tmp_path))
    finally:
        os.chdir(cwd)
    names = set(zipfile.ZipFile(tmp_path / name).namelist())
    missing = [str(p) for p in _asset_files() if f"racon_warp/{p.as_posix()}" not in names]
    assert not missing, f"the wheel lacks {missing}"
