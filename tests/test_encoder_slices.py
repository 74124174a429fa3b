"""Sliced encoder training: three slices, each packed, carried to a fresh folder and resumed, end
with the parameters and scores of one uninterrupted run; changed data or settings are refused;
the time budget stops before a step or an evaluation that would not fit."""

import dataclasses

import jax
import numpy as np
import pytest

from gsrl_jax.encoder import GaussianEncoderConfig, init_params
from gsrl_jax.encoder.slices import (
    DataChanged, NoBudget, SliceData, SlicePlan, StepBudget, TimeBudget, load_trained, read_record, run_slice,
    state_files, summarize,
)
from gsrl_jax.encoder.synthetic import make_multiview
from gsrl_jax.encoder.train import TrainConfig
from gsrl_jax.encoder.training_views import MultiViewData
from gsrl_jax.splat import RasterConfig
from gsrl_jax.split_archive import pack, unpack

H = 16


@pytest.fixture(scope="module")
def setup():
    data = MultiViewData.from_dict(make_multiview(num_states=4, num_views=4, height=H, width=H, seed=2))
    train_data, _ = data.split(0.25)
    # The same scenes from a denser arc: the held-out state's dense camera set.
    dense = MultiViewData.from_dict(make_multiview(num_states=4, num_views=7, height=H, width=H, seed=2))
    dense = dense.take_states(slice(3, 4))
    hand = int(dense.hand_views[0])
    lo, hi = data.depth_range()
    config = GaussianEncoderConfig(height=H, width=H, depth_min=lo, depth_max=hi, num_gaussians=128)
    train = TrainConfig(stage1_steps=3, stage2_steps=3, batch_size=1, log_every=1, ckpt_every=100, png_every=100,
                        warmup_steps=1, lr=1e-3, raster=RasterConfig(capacity=256), progress=False)
    plan = SlicePlan(ablations=("prediction_depth",), milestones=(2,), eval_items=3, final_eval_items=4,
                     render_items=2, eval_batch=2)
    return plan, config, train, SliceData(train_data, dense, agent_view=0, hand_view=hand)


def _leaves(params):
    return [np.asarray(a) for a in jax.tree.leaves(params.variables)]


def test_slices_equal_one_run(setup, tmp_path):
    plan, config, train, data = setup
    whole = run_slice(plan, config, train, data, tmp_path / "whole", NoBudget(), log=lambda s: None)
    assert whole["done"] and len(whole["slices"]) == 1

    # Slices of 2 steps: stage 1 stops at step 2; the next slice ends stage 1 and stops at
    # stage-2 step 2, after the milestone there; the last trains step 3 and scores.
    carried = tmp_path / "carried"
    stops = []
    for i in range(5):
        work = tmp_path / f"machine{i}"  # a fresh machine: only the carried parts come in
        if i:
            unpack(carried, "enc_state", work)
        rec = run_slice(plan, config, train, data, work, StepBudget(2), log=lambda s: None)
        stops.append(rec["slices"][-1].get("stopped", "done"))
        pack(state_files(work), work, carried, "enc_state", part_bytes=1 << 20)
        if rec["done"]:
            break
    assert rec["done"] and len(rec["slices"]) == 3, stops
    assert "stage1 stopped at step 2" in stops[0] and "stage2 stopped at step 2" in stops[1]
    assert not any("/depth/stage1/" in str(f) for f in state_files(work))  # replaced by depth/final

    a = load_trained(tmp_path / "whole", "prediction_depth", config, train)
    b = load_trained(work, "prediction_depth", config, train)
    for x, y in zip(_leaves(a), _leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)
    # Both stages moved their parameters: equal end points are not two untouched initialisations.
    for module, seed in (("extractor", train.seed), ("regressor", 1)):
        init = init_params(jax.random.PRNGKey(seed), config).variables["params"][module]
        assert any(np.any(np.asarray(x) != np.asarray(y)) for x, y in
                   zip(jax.tree.leaves(init), jax.tree.leaves(a.variables["params"][module]))), module
    for key in ("milestones", "final"):
        assert rec["ablations"]["prediction_depth"][key] == whole["ablations"]["prediction_depth"][key], key
    assert (work / "exports" / "heldout_prediction_depth.npz").exists()
    with np.load(work / "exports" / "heldout_prediction_depth.npz") as z:
        assert z["rendered_runtime_pair"].shape == (2, H, H, 3) and z["target_nearest_two"].dtype == np.uint8
    summary = summarize(rec, work)
    assert summary["done"] and summary["progress"]["prediction_depth"] == "done"
    assert [r["stage2_step"] for r in summary["table_iii"]["nearest_two"]] == [2, 3]
    assert set(summary["coverage"]) == {"nearest_two", "runtime_pair"}
    assert summary["table_iii"]["runtime_pair"][1]["total_steps"] == 6


def test_changed_data_or_settings_are_refused(setup, tmp_path):
    plan, config, train, data = setup
    work = tmp_path / "w"
    budget = StepBudget(1)
    budget.steps_left = 0  # records the run, trains nothing
    run_slice(plan, config, train, data, work, budget, log=lambda s: None)
    assert read_record(work)["slices"][0]["stopped"].startswith("too little time")
    other = dataclasses.replace(data, train=data.train.take_states(slice(0, 2)))
    with pytest.raises(DataChanged, match="train data of this slice differ"):
        run_slice(plan, config, train, other, work, StepBudget(1), log=lambda s: None)
    nudged = MultiViewData(data.train.rgb.copy(), data.train.depth, data.train.K, data.train.world_to_cam,
                           data.train.is_hand)
    nudged.rgb[0, 0, 0, 0, 0] ^= 1  # one bit of one pixel: not bit-equal, but close
    notes = []
    budget = StepBudget(1)
    budget.steps_left = 0
    run_slice(plan, config, train, dataclasses.replace(data, train=nudged), work, budget, log=notes.append)
    assert any("not bit-equal" in n for n in notes)
    with pytest.raises(ValueError, match=r"train.stage2_steps"):
        run_slice(plan, config, dataclasses.replace(train, stage2_steps=4), data, work, StepBudget(1))
    with pytest.raises(ValueError, match=r"encoder.refine"):
        run_slice(plan, dataclasses.replace(config, refine=False), train, data, work, StepBudget(1))
    notes = []  # scoring and the variants still to train may change; the record keeps the new plan
    budget = StepBudget(1)
    budget.steps_left = 0
    run_slice(dataclasses.replace(plan, eval_items=2), config, train, data, work, budget, log=notes.append)
    assert any("plan.eval_items" in n for n in notes) and read_record(work)["config"]["plan"]["eval_items"] == 2
    with pytest.raises(ValueError, match="beyond stage 2"):
        run_slice(dataclasses.replace(plan, milestones=(9,)), config, train, data, tmp_path / "x", StepBudget(1))
    with pytest.raises(ValueError, match="ablations"):
        SlicePlan(ablations=("wo_everything",))


def test_time_budget_leaves_room_for_the_next_step_and_evaluation():
    now = [0.0]

    def budget_after(seconds):
        """A budget of 100 s whose phase ran steps of 1 s until `seconds` (the last not yet asked)."""
        now[0] = 0.0
        b = TimeBudget(100.0, reserve_s=10.0, start_s=30.0, eval_s=20.0, clock=lambda: now[0])
        b.phase_started()
        for t in range(seconds):
            now[0] = float(t)
            assert not b.should_stop(t + 1, False), t  # the first asks for 30 + 10 s, then 2 + 10
        now[0] = float(seconds)
        return b

    assert budget_after(0).can_start("train") and budget_after(0).can_start("eval")
    assert not budget_after(88).should_stop(89, False)  # 12 s left: a step of ~2 s and the reserve
    assert budget_after(89).should_stop(90, False)
    assert not budget_after(67).should_stop(68, True)  # 33 s left hold a step, an evaluation of 20, the reserve
    assert budget_after(69).should_stop(70, True)
    b = budget_after(40)
    b.note_eval(45.0)
    assert b.eval_s == 45.0 and b.can_start("eval") and not budget_after(70).can_start("train")
    b.note_eval(5.0)
    assert b.eval_s == 45.0
    with pytest.raises(ValueError):
        TimeBudget(0)
    with pytest.raises(ValueError):
        StepBudget(0)


def test_antialiased_variant_changes_only_the_training_raster():
    """The "antialiased" variant is the paper's encoder trained through anti-aliased splats: its
    encoder config is the base one, and its train config differs only in raster.antialiased
    (the tile capacity and the dilation are kept)."""
    from gsrl_jax.encoder.ablations import ABLATIONS, VARIANTS, ablation_configs

    config = GaussianEncoderConfig(height=16, width=16, num_gaussians=64)
    train = TrainConfig(raster=RasterConfig(capacity=333, eps2d=0.25))
    cfg, tr = ablation_configs("antialiased", config, train)
    assert cfg == config
    assert tr.raster == dataclasses.replace(train.raster, antialiased=True) and not train.raster.antialiased
    assert dataclasses.replace(tr, raster=train.raster) == train
    assert "antialiased" in VARIANTS and "antialiased" not in ABLATIONS  # Table IV stays the paper's
    SlicePlan(ablations=("prediction_depth", "antialiased"))  # a slice chain may train it
