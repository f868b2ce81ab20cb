"""Each file learns: on Pendulum-v1 at its defaults, seed 1, the best deterministic eval return
reaches -250 within 15,000 steps (measured: ddpg -174 at 7.5k, td3 -179 at 10k, ddpgpp -181 at 7.5k);
and every seed of a group of three trained in one process (--num-seeds 3) reaches it as single runs do.
Slow: one in-process run each, stopped at the first evaluation where every seed has reached the target."""
import pytest

from algo_helpers import run_main

TARGET, BUDGET, EVAL_EVERY = -250.0, 15_000, 2_500
CASES = {"ddpg": ("ddpg", []), "td3": ("td3", []), "ddpgpp": ("ddpgpp", []),
         "ddpgpp-propensity": ("ddpgpp", ["--propensity"]),
         "ddpgpp-3-seeds": ("ddpgpp", ["--num-seeds", "3"])}


class Reached(Exception):
    """Raised out of main() by the first evaluation at which every seed has reached the target."""


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_reaches_minus_250_on_pendulum_within_15k_steps(case, request, tmp_path, monkeypatch):
    """Each seed's best deterministic eval return (10 episodes every 2500 steps) reaches -250 by step 15,000."""
    name, extra = CASES[case]
    module = request.getfixturevalue(name)
    returns, evaluate = [], module.evaluate

    def recording_evaluate(*args, **kwargs):
        result = evaluate(*args, **kwargs)
        returns.append([mean for mean, _, _ in result])
        if all(max(seed) >= TARGET for seed in zip(*returns)):
            raise Reached
        return result

    monkeypatch.setattr(module, "evaluate", recording_evaluate)
    try:
        run_main(module, tmp_path, "--env", "Pendulum-v1", "--seed", "1", "--total-timesteps", str(BUDGET),
                 "--eval-every", str(EVAL_EVERY), "--threads", "1", "--no-save-model", *extra, name="run__s{seed}")
    except Reached:
        pass
    per_seed = [[round(r, 1) for r in seed] for seed in zip(*returns)]
    print(f"{case}: eval returns of each seed every {EVAL_EVERY} steps: {per_seed}")
    assert returns and all(max(seed) >= TARGET for seed in zip(*returns)), per_seed
