"""A GIF of one deterministic evaluation episode of a checkpoint: a run's model.pt or a published policy.

    python tools/video.py CHECKPOINT [--out GIF] [--seed S]

The checkpoint is read through its own algorithm file (its "algo", imported from the kit's root), and its actor
plays the evaluation's first episode, seeded S + 100 (S: the checkpoint's seed, unless --seed is given), so that the
return printed is the one its run logged for that episode (on the CPU kind that ran it). Filmed from the MuJoCo
model's "track" camera where it has one (the camera that follows the body), at half size, in 64 colours and about 20
frames a second; every 2nd, 4th, ... frame of it where the GIF would pass 2 MB. Default --out: videos/<checkpoint's
name>-seed<S>.gif beside the checkpoint, as the README's GIFs are (python tools/video.py results/policies/<run>.pt).
MuJoCo renders without a display through MUJOCO_GL (egl where unset; osmesa); where no renderer starts, one line says
why (exit status 1).
Needs imageio (pip install imageio), which the kit does not install."""
import argparse
import importlib.util
import os
import re
import sys
from pathlib import Path

import kit

MAX_BYTES, FPS = 2_000_000, 20
RENDERER = re.compile(r"EGL|OSMesa|GLFW|OpenGL|display|MUJOCO_GL|mjr_makeContext|pygame|DependencyNotInstalled",
                      re.I)  # what a renderer that does not start says


def fail(message):
    raise SystemExit("video.py: " + " ".join(str(message).split()))


def no_video(error):
    """The one line where no renderer starts (error: what it raised), else the error itself."""
    if not RENDERER.search(f"{type(error).__name__} {error}"):
        raise error
    sys.unraisablehook = lambda unraisable: None  # (its half-made context cannot be freed either: no traceback)
    fail(f"no video: {type(error).__name__}: {error} (MuJoCo renders with MUJOCO_GL=egl or osmesa and its library; "
         "set MUJOCO_GL to one this machine has)")


def rendering_env(module, env_id):
    """The env of env_id as module.make_env makes it (checked, registered, flattened), but keeping every frame it
    renders (render_mode rgb_array_list), filmed from the "track" camera where its MuJoCo model has one."""
    import gymnasium as gym
    module.make_env(env_id).close()  # (its checks, and the registration of an env of gymnasium-robotics)
    env = gym.make(env_id, render_mode="rgb_array_list")
    env = gym.wrappers.FlattenObservation(env) if isinstance(env.observation_space, gym.spaces.Dict) else env
    model = getattr(env.unwrapped, "model", None)
    if model is not None and "track" in [model.camera(i).name for i in range(model.ncam)]:
        env.unwrapped.mujoco_renderer.camera_id = model.camera("track").id
    return env


def write_gif(path, frames, fps):
    """frames at half size, 64 colours, about FPS a second, into path: every skip-th frame, skip doubled while the
    file passes MAX_BYTES (and frames are left to drop). Returns the skip."""
    import imageio.v3 as iio
    import numpy as np
    skip = max(1, round(fps / FPS))
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        iio.imwrite(path, np.stack(frames[::skip])[:, ::2, ::2], duration=1000 * skip / fps, loop=0, bits=6)
        if path.stat().st_size <= MAX_BYTES or 2 * skip >= len(frames):
            return skip
        skip *= 2


def video(checkpoint, out=None, seed=None):
    """The GIF of checkpoint's episode seeded seed + 100 into `out` (default: beside it, in videos/); its line."""
    if importlib.util.find_spec("imageio") is None:
        fail("needs the imageio package, which the kit does not install: pip install imageio")
    os.environ.setdefault("MUJOCO_GL", "egl")  # (read as MuJoCo's renderer starts: no display needed)
    import torch
    try:
        ckpt = torch.load(checkpoint, map_location="cpu", weights_only=False, mmap=True)
        algo, env_id, seed = ckpt["algo"], ckpt["env"], ckpt["seed"] if seed is None else seed
    except Exception as error:  # noqa: BLE001 (a missing file, another format: either in one line)
        fail(f"cannot read checkpoint {checkpoint}: {type(error).__name__}: {error}")
    if not (kit.ROOT / f"{algo}.py").is_file():
        fail(f"checkpoint {checkpoint} is of algorithm {algo!r}, which has no file {algo}.py in {kit.ROOT}")
    module = kit.load(algo, "video")
    try:
        kit.quiet()  # (MuJoCo's import reads MUJOCO_GL: a value it does not know fails here)
        env = rendering_env(module, env_id)
        [(episode_return, _, _)] = module.evaluate(kit.actor(module, ckpt, env.action_space), [env], [seed], 1)
        frames = env.render()
    except Exception as error:  # noqa: BLE001 (no_video re-raises all but a renderer's failure to start)
        no_video(error)
    path = Path(out) if out else Path(checkpoint).parent / "videos" / f"{Path(checkpoint).stem}-seed{seed}.gif"
    skip = write_gif(path, frames, env.metadata.get("render_fps", 30))
    return (f"GIF of an episode of return {episode_return:.2f} ({algo}, {env_id}, seed {seed}: episode seed "
            f"{seed + 100}) written to {path}: {len(frames[::skip])} of {len(frames)} frames, "
            f"{path.stat().st_size / 1e6:.2f} MB")


def main(argv=None):
    parser = argparse.ArgumentParser(prog="tools/video.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="a run's model.pt or a published results/policies/<run>.pt")
    parser.add_argument("--out", help="the GIF to write (default: videos/<name>-seed<S>.gif beside the checkpoint)")
    parser.add_argument("--seed", type=int, help="the episode seeded S + 100 (default: the checkpoint's seed)")
    args = parser.parse_args(argv)
    kit.require()
    print(video(args.checkpoint, args.out, args.seed))


if __name__ == "__main__":
    main()
