"""The cost of a checkpoint with the replay buffer inside it: times the file's own save() of a run whose buffer holds
ROWS rows (random numbers), ROUNDS times, and prints the size of model.pt and each write's seconds.

    python tools/checkpoint_cost.py [--file ddpgpp.py] [--env Humanoid-v4] [--rounds 3] ROWS [ROWS ...]

Writes under a temporary folder next to the current one (its disk is the one measured) and removes it."""
import argparse
import shutil
import tempfile
import time
from pathlib import Path

import kit

kit.require()
import numpy as np  # noqa: E402
import torch  # noqa: E402


def cost(module, env_id, rows, rounds, where):
    """model.pt's bytes and the seconds of each of `rounds` checkpoints of one seed whose buffer holds `rows` rows."""
    args = module.parse_args(["--env", env_id, "--total-timesteps", str(rows), "--learning-starts", "0",
                              "--output-dir", str(where), "--run-name", f"rows{rows}"])
    env = module.make_env(env_id)
    env.reset(seed=1)
    obs_dim, act_dim, space = env.observation_space.shape[0], env.action_space.shape[0], env.action_space
    device, rngs = module.set_up_torch(args), [torch.Generator().manual_seed(1)]
    agent = module.make_agent(args, obs_dim, act_dim, space.low, space.high, rngs)
    buffer = module.ReplayBuffer(1, rows, obs_dim, act_dim, device)
    buffer.data.uniform_()
    buffer.added = rows
    seconds = []
    with module.run_folders(args, [1], device, 0) as run:
        for _ in range(rounds):
            start = time.perf_counter()
            module.save(run, rows, 0, agent, buffer, rngs, [env], np.ones(1, dtype=bool))
            seconds.append(time.perf_counter() - start)
    return (run.folders[0] / "model.pt").stat().st_size, seconds


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rows", type=int, nargs="+")
    parser.add_argument("--file", default="ddpgpp.py")
    parser.add_argument("--env", default="Humanoid-v4")
    parser.add_argument("--rounds", type=int, default=3)
    a = parser.parse_args()
    module = kit.load(Path(__file__).resolve().parents[1] / a.file, "checkpoint_cost")
    where = Path(tempfile.mkdtemp(prefix="checkpoint-cost-", dir="."))
    try:
        for rows in a.rows:
            size, seconds = cost(module, a.env, rows, a.rounds, where)
            print(f"{a.env} {rows} rows: model.pt {size / 1e9:.2f} GB, written in "
                  + ", ".join(f"{s:.1f}" for s in seconds) + f" s ({size / 1e6 / np.median(seconds):.0f} MB/s median)")
    finally:
        shutil.rmtree(where)


if __name__ == "__main__":
    main()
