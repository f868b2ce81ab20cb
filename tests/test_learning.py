"""Each file learns: on Pendulum-v1 at its defaults, seed 1, the best deterministic eval return
reaches -250 within 15,000 steps (measured: ddpg -174 at 7.5k, td3 -179 at 10k, ddpgpp -181 at 7.5k).
Slow: one in-process run each, stopped at the first evaluation that reaches the target."""
import pytest

from algo_helpers import run_main

TARGET, BUDGET, EVAL_EVERY = -250.0, 15_000, 2_500
CASES = {"ddpg": ("ddpg", []), "td3": ("td3", []), "ddpgpp": ("ddpgpp", []),
         "ddpgpp-propensity": ("ddpgpp", ["--propensity"])}


class Reached(Exception):
    """Raised out of main() by the first evaluation at or above the target."""


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_reaches_minus_250_on_pendulum_within_15k_steps(case, request, tmp_path, monkeypatch):
    """The best deterministic eval return (10 episodes every 2500 steps) reaches -250 by step 15,000."""
    name, extra = CASES[case]
    module = request.getfixturevalue(name)
    returns, evaluate = [], module.evaluate

    def recording_evaluate(*args, **kwargs):
        result = evaluate(*args, **kwargs)
        returns.append(result[0])
        if result[0] >= TARGET:
            raise Reached
        return result

    monkeypatch.setattr(module, "evaluate", recording_evaluate)
    try:
        run_main(module, tmp_path, "--env", "Pendulum-v1", "--seed", "1", "--total-timesteps", str(BUDGET),
                 "--eval-every", str(EVAL_EVERY), "--threads", "1", "--no-save-model", *extra)
    except Reached:
        pass
    print(f"{case}: eval returns every {EVAL_EVERY} steps: {[round(r, 1) for r in returns]}")
    assert returns and max(returns) >= TARGET, f"eval returns every {EVAL_EVERY} steps: {returns}"
