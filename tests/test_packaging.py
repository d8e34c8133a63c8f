"""Packaging: the license is an SPDX expression (PEP 639), not the TOML table that setuptools stops
building after 2027-02-18."""

import importlib.metadata

import tomllib
from _scripts import ROOT


def test_license_is_an_spdx_expression_with_its_file():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["license"] == "MIT" and project["license-files"] == ["LICENSE"]
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")
    metadata = importlib.metadata.metadata("sb3-lorasa")  # what `pip install -e .` built from it
    assert metadata["License-Expression"] == "MIT" and "LICENSE" in metadata.get_all("License-File")
