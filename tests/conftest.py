"""Shared fixtures: the three algorithm files imported as modules.

KIT_DIR (default: the repository root) names the folder they are imported from, so the mutation
check can point the same tests at deliberately broken copies. KIT_TIMEOUT_SCALE (default 1) multiplies
every time limit of the tests (algo_helpers.seconds), for a slow or busy machine.

Every test starts from the state it has when it runs alone (fresh_process_state): the global random generators
seeded, torch's process-wide settings that main() changes put back, and os.environ, the working folder, the
signal handlers, gymnasium's registry of envs and sys.modules as they were before it, and no run folder held.
KIT_TEST_ORDER=reverse runs the collected tests in reverse order, to show a test that depends on another having run
before it (CI runs each file's tests in file order in one worker process, --dist loadgroup, but for SPREAD's)."""
import importlib.util
import os
import random
import signal
import site
import sys
import sysconfig
import types
from pathlib import Path

import gymnasium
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
SPREAD = ("test_learning.py", "test_mutations.py", "test_digits.py")  # long cases that share nothing: spread by case
# Where Python's own library and the installed packages lie: a module imported from there may stay imported after
# the test that first imported it
LIBRARY = {Path(p).resolve() for p in [*(sysconfig.get_paths()[key] for key in ("stdlib", "platstdlib", "purelib",
                                                                               "platlib")),
                                       *site.getsitepackages(), site.getusersitepackages()]}
LOADED = []  # every kit module load() made (the session's fixtures): none may hold a run folder between tests


@pytest.fixture(autouse=True)
def fresh_process_state():
    """Before each test: torch's, numpy's and random's global generators seeded 0 (a test draws the same numbers
    whatever ran before it), torch's threads, denormal flushing (off), deterministic algorithms and default dtype as
    at the process's start. After it: os.environ, the working folder, the SIGINT/SIGTERM handlers, gymnasium's
    registry (restore_registry) and sys.modules (restore_modules) as before it; and the run folders a kit module
    still holds (its HELD, which main() empties however it ends) let go of, failing the test that left them held."""
    torch.manual_seed(0)
    np.random.seed(0)
    random.seed(0)
    torch.set_num_threads(START["threads"])
    torch.set_flush_denormal(False)
    if torch.are_deterministic_algorithms_enabled() != START["deterministic"]:  # (a call imports torch's compiler)
        torch.use_deterministic_algorithms(START["deterministic"])
    torch.set_default_dtype(START["dtype"])
    environ, cwd, handlers = dict(os.environ), os.getcwd(), {s: signal.getsignal(s) for s in SIGNALS}
    registry, modules = dict(gymnasium.envs.registration.registry), dict(sys.modules)
    yield
    for key in set(os.environ) - set(environ) - {"PYTEST_CURRENT_TEST"}:  # (pytest's own, it removes it itself)
        del os.environ[key]
    os.environ.update({key: value for key, value in environ.items() if key != "PYTEST_CURRENT_TEST"})
    os.chdir(cwd)
    for s, handler in handlers.items():
        signal.signal(s, handler)
    restore_registry(registry)
    restore_modules(modules)
    held = let_go()
    if held:
        pytest.fail(f"the test left run folders held, their .lock open (now let go of): {held}", pytrace=False)


def let_go():
    """The run folders that kit modules (load's) hold, {module: their .lock files}, each let go of."""
    held = {}
    for module in LOADED:
        if getattr(module, "HELD", None):
            held.setdefault(module.__name__, []).extend(f.name for f in module.HELD)
            while module.HELD:
                module.HELD.pop().close()
    return held


def installed(module):
    """Whether a sys.modules entry was imported from Python's library or an installed package (LIBRARY, or built
    in): such a module stays imported once a test imported it (a second import of an extension module, or of a part
    of torch, is not a fresh one); a module of a test's own (from its tmp_path, from tests/) or an object a test put
    into sys.modules goes with that test. A module with no place on disk goes as its loader's module does (or its
    package's)."""
    if not isinstance(module, types.ModuleType):
        return False
    spec = getattr(module, "__spec__", None)
    if spec is not None and spec.origin in ("built-in", "frozen"):
        return True
    origin = spec.origin if spec is not None and spec.has_location else getattr(module, "__file__", None)
    places = [origin] if origin else [*(getattr(spec, "submodule_search_locations", None) or ()),
                                      *(getattr(module, "__path__", None) or ())]
    if not places:  # made at run time: as where its loader comes from says (torch makes some), else its package
        if getattr(spec, "loader", None) is not None:
            return from_installed(type(spec.loader).__module__)
        name = getattr(module, "__name__", None)
        return isinstance(name, str) and "." in name and from_installed(name.rpartition(".")[0])
    return all(any(Path(p).resolve().is_relative_to(library) for library in LIBRARY) for p in places)


def from_installed(name):
    """Whether the module of this dotted name (or the nearest of its packages imported) is installed."""
    while name:
        if name in sys.modules:
            return installed(sys.modules[name])
        name = name.rpartition(".")[0]
    return False


def restore_registry(before):
    """gymnasium's registry as before the test: the ids the test registered removed (gym.register of an env of a
    test's own, directly or by importing a module of its own that does), and any it removed or replaced put back.
    Ids registered by an installed package on its import (gymnasium_robotics, which make_env imports) stay, with that
    package: it stays imported, and would not register them again."""
    registry = gymnasium.envs.registration.registry
    for env_id in set(registry) - set(before):
        entry = registry[env_id].entry_point
        if not from_installed(entry.split(":")[0] if isinstance(entry, str) else getattr(entry, "__module__", "")):
            del registry[env_id]
    for env_id, spec in before.items():
        if registry.get(env_id) is not spec:
            registry[env_id] = spec


def restore_modules(before):
    """sys.modules as before the test, but for the kit modules (load's, kept for the session) and the installed
    modules the test imported for the first time (installed): the others it added are removed, and what it removed
    or replaced is put back."""
    for name in set(sys.modules) - set(before):
        if not name.startswith("kit_") and not installed(sys.modules[name]):
            del sys.modules[name]
    for name, module in before.items():
        if not name.startswith("kit_") and sys.modules.get(name) is not module:
            sys.modules[name] = module


def pytest_report_header():
    from algo_helpers import REFERENCE, TIMEOUT_SCALE, measured, slowness
    return (f"kit time limits: x {slowness():.2f} (this machine's workload {measured():.3f} s against the reference "
            f"machine's {REFERENCE} s) x KIT_TIMEOUT_SCALE={TIMEOUT_SCALE:g}")


def pytest_configure(config):
    config.addinivalue_line("markers", "xdist_group: the xdist unit a test is in (its file, or itself in SPREAD's)")


def pytest_collection_modifyitems(items):
    """Under xdist's --dist loadgroup (CI's) each test file runs whole, in file order, in one worker process, but for
    the long independent cases of SPREAD's files: each of those is a unit of its own, taken after the whole files by
    whichever worker is free, so that neither worker idles at the end. KIT_TEST_ORDER=reverse: the tests in reverse
    order (any other value but empty is refused)."""
    order = os.environ.get("KIT_TEST_ORDER", "")
    if order not in ("", "reverse"):
        raise pytest.UsageError(f"KIT_TEST_ORDER={order!r}: only 'reverse' (or unset)")
    items.sort(key=lambda item: item.path.name in SPREAD)  # (stable: each file's order kept)
    for item in items:
        item.add_marker(pytest.mark.xdist_group(item.nodeid if item.path.name in SPREAD else item.path.name))
    if order == "reverse":
        items.reverse()


def load(name):
    """Import KIT_DIR/<name>.py as a fresh module named kit_<name>."""
    spec = importlib.util.spec_from_file_location(f"kit_{name}", KIT_DIR / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    LOADED.append(module)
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
