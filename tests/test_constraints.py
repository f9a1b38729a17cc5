"""``constraints.txt`` pins the library versions that made the published results; it must
stay installable with the project's own requirements and pin every package whose version
a run records."""

from __future__ import annotations

from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from recipes.common import provenance

tomllib = pytest.importorskip("tomllib", reason="tomllib is in the standard library from 3.11")

ROOT = Path(__file__).resolve().parents[1]
# Optional, and installed in an environment of its own (it pins gymnasium<1.3).
NOT_PINNED = {"myosuite"}


def pins() -> dict[str, str]:
    out = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        name, sep, version = line.partition("==")
        assert sep and version, f"constraints.txt: {line!r} is not 'name==version'"
        out[canonicalize_name(name)] = version.strip()
    return out


def project_requirements() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    lines = list(project["dependencies"])
    for extra in ("dmc", "gym", "dev"):
        lines += project["optional-dependencies"][extra]
    return [Requirement(line) for line in lines]


def test_every_package_a_run_records_is_pinned():
    recorded = {canonicalize_name(p) for p in provenance.PACKAGES} - NOT_PINNED
    assert recorded <= set(pins()), sorted(recorded - set(pins()))


@pytest.mark.parametrize("requirement", project_requirements(), ids=str)
def test_pins_satisfy_the_project_requirements(requirement):
    version = pins().get(canonicalize_name(requirement.name))
    if version is not None:
        assert requirement.specifier.contains(version, prereleases=True), (
            f"constraints.txt pins {requirement.name}=={version}, outside pyproject's "
            f"{requirement}"
        )
