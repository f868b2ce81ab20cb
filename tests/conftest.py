"""Shared fixtures: the three algorithm files imported as modules.

KIT_DIR (default: the repository root) names the folder they are imported from, so the mutation
check can point the same tests at deliberately broken copies. KIT_TIMEOUT_SCALE (default 1) multiplies
every time limit of the tests (algo_helpers.seconds), for a slow or busy machine.

Every test starts from the state it has when it runs alone (fresh_process_state): the global random generators
seeded, torch's process-wide settings that main() changes put back, and os.environ, the working folder and the
signal handlers as they were before it. KIT_TEST_ORDER=reverse runs the collected tests in reverse order, to show
a test that depends on another having run before it (CI runs each file's tests in file order in one worker process:
--dist loadfile)."""
import importlib.util
import os
import random
import signal
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
KIT_DIR = Path(os.environ.get("KIT_DIR", ROOT))
ALGOS = ("ddpg", "td3", "ddpgpp")
# torch's settings as the process starts (main() sets the threads, flushes denormals, may make torch deterministic)
START = {"threads": torch.get_num_threads(), "deterministic": torch.are_deterministic_algorithms_enabled(),
         "dtype": torch.get_default_dtype()}
SIGNALS = (signal.SIGINT, signal.SIGTERM)


@pytest.fixture(autouse=True)
def fresh_process_state():
    """Before each test: torch's, numpy's and random's global generators seeded 0 (a test draws the same numbers
    whatever ran before it), torch's threads, denormal flushing (off), deterministic algorithms and default dtype as
    at the process's start. After it: os.environ, the working folder and the SIGINT/SIGTERM handlers as before it."""
    torch.manual_seed(0)
    np.random.seed(0)
    random.seed(0)
    torch.set_num_threads(START["threads"])
    torch.set_flush_denormal(False)
    if torch.are_deterministic_algorithms_enabled() != START["deterministic"]:  # (a call imports torch's compiler)
        torch.use_deterministic_algorithms(START["deterministic"])
    torch.set_default_dtype(START["dtype"])
    environ, cwd, handlers = dict(os.environ), os.getcwd(), {s: signal.getsignal(s) for s in SIGNALS}
    yield
    for key in set(os.environ) - set(environ) - {"PYTEST_CURRENT_TEST"}:  # (pytest's own, it removes it itself)
        del os.environ[key]
    os.environ.update({key: value for key, value in environ.items() if key != "PYTEST_CURRENT_TEST"})
    os.chdir(cwd)
    for s, handler in handlers.items():
        signal.signal(s, handler)


def pytest_report_header():
    from algo_helpers import REFERENCE, TIMEOUT_SCALE, measured, slowness
    return (f"kit time limits: x {slowness():.2f} (this machine's workload {measured():.3f} s against the reference "
            f"machine's {REFERENCE} s) x KIT_TIMEOUT_SCALE={TIMEOUT_SCALE:g}")


def pytest_collection_modifyitems(items):
    """KIT_TEST_ORDER=reverse: the tests in reverse order (any other value but empty is refused)."""
    order = os.environ.get("KIT_TEST_ORDER", "")
    if order not in ("", "reverse"):
        raise pytest.UsageError(f"KIT_TEST_ORDER={order!r}: only 'reverse' (or unset)")
    if order == "reverse":
        items.reverse()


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
