"""The Transport expert closed-loop in robosuite itself (native MuJoCo, CPU): on two seeds it
takes the lid off, hands the hammer over, and ends with the hammer in the target bin and the
trash in the trash bin (robosuite's TwoArmTransport._check_success) within robomimic's 700 steps.

One episode is ~400-550 control steps, ~15-25 s on a 2-core CPU; robosuite needs no MJX compile.
"""

import pytest

pytest.importorskip("robosuite")

from gsrl_jax.data.experts.robosuite_rollout import HORIZONS, robosuite_success_rate  # noqa: E402

SEEDS = (0, 1)


@pytest.fixture(scope="module")
def transport_episodes():
    return {seed: robosuite_success_rate("transport", 1, seed=seed, progress=False)
            for seed in SEEDS}


@pytest.mark.parametrize("seed", SEEDS)
def test_transport_expert_succeeds_in_robosuite(transport_episodes, seed):
    res = transport_episodes[seed]
    assert res["episodes"] == 1 and res["horizon"] == HORIZONS["transport"] == 700
    assert res["success"] == [True], (
        f"seed {seed}: the Transport expert did not finish in {res['horizon']} steps")
    # both arms have a lot to do: a success in under ~250 steps would mean a skipped stage
    assert 250 < res["lengths"][0] < res["horizon"]
