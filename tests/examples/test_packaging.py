"""pyproject.toml: an SPDX license string, every package of the tree installed by a plain
``pip install .``, and the extra that README's pandas / duckdb snippet names."""

from __future__ import annotations

import tomllib

from setuptools.config.pyprojecttoml import validate

from tests.conftest import REPO

PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())


def test_the_license_is_an_spdx_expression_and_the_file_validates():
    assert PYPROJECT["project"]["license"] == "Apache-2.0"
    assert any(r.startswith("setuptools>=77") for r in PYPROJECT["build-system"]["requires"])  # PEP 639 strings
    assert validate(PYPROJECT, str(REPO / "pyproject.toml"))


def test_every_package_of_the_tree_is_installed():
    packages = set(PYPROJECT["tool"]["setuptools"]["packages"])
    found = {"labelfactory." + ".".join(p.parent.relative_to(REPO / "labelfactory").parts)
             for p in (REPO / "labelfactory").rglob("*.py") if "__pycache__" not in p.parts}
    found = {f.rstrip(".") for f in found}
    assert found <= packages, f"not installed by `pip install .`: {sorted(found - packages)}"


def test_the_query_extra_holds_what_the_pool_snippet_imports():
    assert {r.split(">")[0] for r in PYPROJECT["project"]["optional-dependencies"]["query"]} == {"pandas", "duckdb"}
