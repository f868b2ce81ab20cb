"""Shared fixtures: the three algorithm files imported as modules.

KIT_DIR (default: the repository root) names the folder they are imported from, so the mutation
check can point the same tests at deliberately broken copies. KIT_TIMEOUT_SCALE (default 1) multiplies
every time limit of the tests (algo_helpers.seconds), for a slow or busy machine."""
import importlib.util
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
KIT_DIR = Path(os.environ.get("KIT_DIR", ROOT))
ALGOS = ("ddpg", "td3", "ddpgpp")


def load(name):
    """Import KIT_DIR/<name>.py as a fresh module named kit_<name>."""
    spec = importlib.util.spec_from_file_location(f"kit_{name}", KIT_DIR / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def ddpg():
    return load("ddpg")


@pytest.fixture(scope="session")
def td3():
    return load("td3")


@pytest.fixture(scope="session")
def ddpgpp():
    return load("ddpgpp")


@pytest.fixture(scope="session", params=ALGOS)
def algo(request):
    """Each of the three files in turn."""
    return load(request.param)
