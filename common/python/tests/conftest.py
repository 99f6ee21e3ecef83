"""Where the tests find the repository's binaries and files."""

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]


def _binary(name):
    path = Path(os.environ.get(f"DIALNAV_{name.upper()}", ROOT / "target" / "release" / name))
    if not path.is_file():
        pytest.fail(f"{path} is missing: build it first (scripts/test builds target/release/{name})")
    return path


@pytest.fixture(scope="session")
def actor():
    """The actor binary (its `env-pipe` is the reference simulator)."""
    return _binary("actor")


@pytest.fixture(scope="session")
def learner():
    """The learner binary (its `transcript` is the reference rendering)."""
    return _binary("learner")


@pytest.fixture(scope="session")
def six_rooms():
    """A generated 6-room domain kept in the repository."""
    return ROOT / "docs" / "results" / "houses6" / "domain.toml"
