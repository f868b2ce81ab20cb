"""The committed final policies of the hopper sweep (results/policies, written by `./run.sh policies`): each holds
only what --eval-only needs, and evaluates as its run's final evaluation did."""
import csv

import pytest
import torch

from conftest import ROOT, load

POLICIES = ROOT / "results" / "policies"
# One 1M-step policy per method whose runs have finished and been committed
COMMITTED = ["hopper__Hopper-v4__td3__s3", "hopper__Hopper-v4__ddpgpp__propensity__s3", "hopper__Hopper-v4__ddpgpp__s3"]


@pytest.mark.parametrize("name", COMMITTED)
def test_a_committed_policy_evaluates_as_its_run_did(name):
    """--eval-only on the policy, at the run's one torch thread, gives its run's logged final eval return (exactly
    on this project's machines; 2 % allows another CPU's arithmetic), with the episodes of the run's seed."""
    policy = torch.load(POLICIES / f"{name}.pt", map_location="cpu", weights_only=False)
    assert set(policy) == {"algo", "env", "hidden_size", "seed", "obs_dim", "act_dim", "step", "args", "actor"}
    assert (POLICIES / f"{name}.pt").stat().st_size < 1_000_000
    rows = list(csv.DictReader(open(ROOT / "results" / "runs" / name / "metrics.csv")))
    assert policy["step"] == int(rows[-1]["step"]) == policy["args"]["total_timesteps"] == 1_000_000
    result = load(policy["algo"]).main(["--env", "Hopper-v4", "--eval-only", "--threads", "1",
                                        "--checkpoint", str(POLICIES / f"{name}.pt")])
    assert result["eval_return"] == pytest.approx(float(rows[-1]["eval_return"]), rel=0.02)
    assert result["eval_return"] > 1000  # a policy that hops, not one that falls at once
