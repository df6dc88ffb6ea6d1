"""Learning test: ReLara solves mountain_car (return > 80 in at least 2 of 3 seeds), and
plain SAC with the same budget is recorded beside it (the paper's point).

Marked slow: run it deliberately with `pytest -m slow tests/test_learning.py`.

Measured on the 2-core CPU (no GPU), seeds 0, 1, 2 vmapped in one program: with the budget
below, ReLara takes about 225 s (about 20 s compile, 204 s training: 2,000 iterations of 256
envs, 8 gradient steps of each agent at batch 256) and the whole test (ReLara, then SAC)
took 6 min 59 s. THE TEST DOES NOT PASS: ReLara's final returns were [-14.2, 40.6, -18.1]
(success rates 0.00, 0.70, 0.00): only seed 1 learns to reach the flag (it peaks at 100%
success, 79-85 return, around 360k-410k env steps, then degrades); seeds 0 and 2 reach the
flag once or twice early on and then settle on small actions. Plain SAC (`reward_agent=off`)
with the same budget does not solve it either: final returns [-13.7, -13.7, -13.7], success
rate 0 in every seed (SAC's chunk-by-chunk curve was not inspected). Other processes shared
the 2 cores during these measurements, so wall times vary by up to about 2x.

This is the best of twelve budgets tried in one ~75-minute search (five of them stopped
early once they were clearly failing; the runs are deterministic, so the numbers above reproduce).
What mattered: a faster α (alpha_lr 3e-3; at 1e-4 the policy stays uniform and i.i.d.
uniform actions never reach the flag), a short burn-in (10 iterations) so that exploration
comes from the policy network, and a reward agent that stays structured (entropy off, a
small actor_lr): with the default autotuned reward agent the suggested reward stays uniform
noise (std 0.58), and with entropy off at the default actor_lr it saturates at +1 everywhere
within ~200k steps; either way the policy agent learns to stand still. Which seeds succeed
depends on the random reward field of each seed, so no budget found solves 2 of 3.

Caveat: this budget departs from the paper's reward agent. With entropy off and actor_lr 1e-5
the reward agent barely learns, so its suggestion is close to a fixed random reward field;
seed 1's success is therefore not evidence for ReLara as specified. The GPU study (Table 1,
docs/results.md) is where ReLara runs with its own settings.
"""

import numpy as np
import pytest

from relara_jax import runner
from relara_jax.cli import compose

BUDGET = [
    "env=mountain_car", "seed=[0,1,2]", "num_envs=256", "grad_steps=8", "chunk_steps=51200", "total_steps=512000",
    "policy_agent.batch_size=256", "reward_agent.batch_size=256", "policy_agent.hidden=[64,64]", "reward_agent.width=64",
    "reward_agent.blocks=2", "policy_agent.alpha_lr=3e-3", "policy_agent.target_entropy=0.4", "reward_agent.entropy=off",
    "reward_agent.actor_lr=1e-5", "policy_agent.burn_in=2560", "reward_agent.burn_in=2560", "policy_agent.tau=0.02",
    "reward_agent.tau=0.02", "beta=0.5", "policy_agent.buffer_size=300000", "reward_agent.buffer_size=300000",
    "progress=false", "tensorboard=false",
]


def final_returns(result, num_runs):
    return final_metric(result, num_runs, "episode_return_mean")


def final_metric(result, num_runs, name):
    """Each run's `name` in the last chunk in which one of its episodes ended."""
    last = {}
    for row in result.rows:
        if row["episode_return_mean"] is not None and not np.isnan(row["episode_return_mean"]):
            last[row["run"]] = row[name]
    return [last.get(run, float("nan")) for run in range(num_runs)]


@pytest.mark.slow
def test_relara_solves_mountain_car_and_sac_is_recorded():
    relara = runner.train(compose(BUDGET), write=False)
    sac = runner.train(compose(BUDGET + ["reward_agent=off"]), write=False)
    relara_returns, sac_returns = final_returns(relara, 3), final_returns(sac, 3)
    relara_success, sac_success = final_metric(relara, 3, "success_rate"), final_metric(sac, 3, "success_rate")
    print(f"ReLara final returns {relara_returns} (success rates {relara_success}); "
          f"SAC final returns {sac_returns} (success rates {sac_success})")
    assert sum(r > 80 for r in relara_returns) >= 2, f"ReLara did not solve mountain_car: {relara_returns}"
