"""What run.sh's Python tools share: the kit's packages checked in one line, an algorithm file imported by path, and
a checkpoint's actor made through its file.

Plain Python 3 without the kit's packages, so that a Python that lacks them is told so in one line."""
import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("torch", "gymnasium", "mujoco", "numpy")  # requirements.txt's (the module names)
INSTALL = "pip install torch==2.13.0 && pip install -r requirements.txt"


def missing_packages():
    """The one-line reason this Python cannot run the kit, or None: the packages of requirements.txt it lacks."""
    lacks = [name for name in PACKAGES if importlib.util.find_spec(name) is None]
    if not lacks:
        return None
    return (f"{sys.executable} lacks {', '.join(lacks)}: install the kit's packages with it ({INSTALL}, in "
            f"{ROOT}), or point PYTHON at a Python that has them (e.g. PYTHON={ROOT}/.venv/bin/python)")


def require():
    """Exit with the one-line reason (status 1) where this Python lacks the kit's packages."""
    reason = missing_packages()
    if reason:
        raise SystemExit(f"run.sh: error: {reason}")


def load(file, prefix="kit"):
    """Import an algorithm file (a path, or a name of the kit's: "td3") as a fresh module."""
    path = Path(file) if str(file).endswith(".py") else ROOT / f"{file}.py"
    spec = importlib.util.spec_from_file_location(f"{prefix}_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def quiet():
    """Warnings off for a tool that makes the files' envs: gymnasium's ("v4 is out of date"), and MuJoCo's, which it
    prints itself (a model's deprecated attribute) until a file's make_env hands them to Python's warnings."""
    import warnings

    import mujoco
    warnings.simplefilter("ignore")
    mujoco.set_mju_user_warning(lambda text: None)


def actor(module, ckpt, space):
    """The actor of a checkpoint (a run's model.pt or a published policy, loaded) as its file `module` makes it, for
    the env's action space `space`, its weights the checkpoint's: one seed, for module.act and module.evaluate."""
    import torch
    net = module.Actor(ckpt["obs_dim"], ckpt["act_dim"], ckpt["hidden_size"], space.low, space.high,
                       [torch.Generator().manual_seed(0)])
    with torch.no_grad():
        for name, t in net.named_parameters():
            t[0] = ckpt["actor"][name]
    return net
