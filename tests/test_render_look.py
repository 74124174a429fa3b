"""A run's render look (Preset.render_look -> gsrl_jax.sim.render.RenderConfig): how it is written,
recorded in a dataset, followed by whatever renders the dataset's states again, and checked by the
evaluation. The look used here is "flat:4" (the flat shading with robosuite's four MSAA colour
samples): it differs from the default in every pixel edge, and needs no MuJoCo lighting tables."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from gsrl_jax.data import object_replacement as rep
from gsrl_jax.data.robomimic_io import DatasetWriter, RobomimicDataset
from gsrl_jax.sim.render import (RENDERER, RenderConfig, config_from_look, config_from_spec, look_record,
                                 renderer_id, renderer_tag)

SIZE = 16
CAMERAS = ("agentview", "robot0_eye_in_hand")
LOOK = RenderConfig(samples=4)


def test_specs_parse_to_configs_and_refuse_what_the_renderer_refuses():
    assert config_from_spec("flat") == RenderConfig()
    assert config_from_spec("mujoco") == RenderConfig(shading="mujoco")
    assert config_from_spec("mujoco:1") == RenderConfig(shading="mujoco", samples=1)
    assert config_from_spec("mujoco:4:triangles") == RenderConfig(shading="mujoco", samples=4, meshes="triangles")
    assert config_from_spec("flat::triangles") == RenderConfig(meshes="triangles")
    assert config_from_spec("mujoco:4:triangles@1.5") == RenderConfig(shading="mujoco", samples=4, meshes="triangles",
                                                                      mesh_error=1.5e-3)
    assert config_from_spec("mujoco:4:triangles@1:2") == RenderConfig(shading="mujoco", samples=4, meshes="triangles",
                                                                      mesh_error=1e-3, transparent_layers=2)
    for bad, words in (("", "SHADING"), ("glossy", "shading"), ("flat:2", "samples"), ("flat:x", "number"),
                       ("flat:1:wire", "meshes"), ("a:1:b:c:d", "SHADING"), ("flat:1:proxies:x", "LAYERS"),
                       ("flat:1:proxies:3", "transparent_layers"), ("flat:1:triangles@x", "millimetres"),
                       ("flat:1:proxies@1", "triangles"), ("flat:1:triangles@-1", "mesh_error")):
        with pytest.raises(ValueError, match=words):
            config_from_spec(bad)


def test_the_default_keeps_its_tag_and_other_looks_name_theirs():
    assert renderer_tag(RenderConfig()) == "r2"  # the cached datasets' names stay what they were
    assert renderer_tag(LOOK) == "r3-flat4-proxies"
    assert renderer_tag(config_from_spec("mujoco:4:triangles")) == "r5-mujoco4-triangles"
    tags = {renderer_tag(config_from_spec(s)) for s in ("flat", "flat:4", "mujoco", "mujoco:1", "flat::triangles",
                                                        "mujoco::triangles", "mujoco:1:triangles",
                                                        "mujoco:1:triangles@1", "mujoco:1:triangles@2")}
    assert len(tags) == 9
    assert renderer_tag(config_from_spec("mujoco:4:triangles@1")) == "r5-mujoco4-triangles1mm"
    assert "decimated within 0.5 mm" in renderer_id(config_from_spec("mujoco:4:triangles@0.5"))[1]


def test_a_look_survives_its_json_record():
    # A look without decimation records no mesh_error, as records made before the field did.
    assert "mesh_error" not in look_record(config_from_spec("mujoco:4:triangles"))
    for config in (RenderConfig(), LOOK, config_from_spec("mujoco:1:triangles"), config_from_spec("flat::triangles@2"),
                   RenderConfig(light_dir=(0.0, 1.0, 1.0), background_rgb=(9, 9, 9))):
        assert config_from_look(json.loads(json.dumps(look_record(config)))) == config
    assert config_from_look(None) == RenderConfig()
    with pytest.raises(ValueError, match="cull"):
        config_from_look({"cull": "view"})  # culling changes the cost, never the pixels


def test_presets_check_their_look_and_old_records_drew_the_flat_one():
    from experiments.presets import CPU, apply_overrides, preset_from_record, render_config
    from experiments.run_keys import check_resumable, run_key
    import dataclasses
    import types

    assert render_config(CPU) == RenderConfig()
    assert render_config(apply_overrides(CPU, ["render_look=mujoco:4:triangles"])).meshes == "triangles"
    with pytest.raises(ValueError, match="render_look='glossy'"):
        apply_overrides(CPU, ["render_look=glossy"])
    old = {k: v for k, v in dataclasses.asdict(CPU).items() if k != "render_look"}
    assert preset_from_record(old).render_look == "flat"
    args = types.SimpleNamespace(dataset=None)
    record = run_key(args, CPU)
    record["preset"].pop("render_look")  # a run from before the field resumes under the flat look
    check_resumable(record, run_key(args, CPU), workdir="x")
    from experiments.run_keys import StaleRunError

    with pytest.raises(StaleRunError, match="render_look"):
        check_resumable(record, run_key(args, apply_overrides(CPU, ["render_look=flat:4"])), workdir="x")


@pytest.fixture(scope="module")
def lift_env():
    from gsrl_jax.sim.env import make_env

    return make_env("lift")


@pytest.fixture(scope="module")
def looked_source(lift_env, tmp_path_factory):
    """A one-demo dataset whose images were drawn with LOOK, and which records it, as
    gsrl_jax.data.generate writes it."""
    from gsrl_jax.data.observe import batched_observer, observe_states

    flat0 = np.asarray(lift_env.flat_state(lift_env.reset(jax.random.PRNGKey(5))), np.float64)
    arm = np.asarray(lift_env.robots[0].arm_qpos)
    states = np.stack([flat0 + np.isin(np.arange(len(flat0)), 1 + arm) * 0.03 * t for t in range(4)])
    frames = observe_states(batched_observer(lift_env, CAMERAS, SIZE, SIZE, True, LOOK), states, 4)
    path = tmp_path_factory.mktemp("look") / "lift_flat4.hdf5"
    n = len(states)
    attrs = {"renderer": renderer_id(LOOK)[1], "render_look": json.dumps(look_record(LOOK))}
    with DatasetWriter(path, {"env_name": "Lift", "type": 1, "env_kwargs": {}}, attrs=attrs) as writer:
        writer.add_demo({"states": states, "actions": np.zeros((n, 7)), "rewards": np.zeros(n),
                         "dones": np.eye(n)[-1], "obs": frames, "next_obs": frames})
    return path, states


def _frames(env, states, look):
    from gsrl_jax.data.observe import batched_observer, observe_states

    return observe_states(batched_observer(env, CAMERAS, SIZE, SIZE, True, look), np.asarray(states, np.float32), 4)


def test_the_dataset_records_its_look_and_files_without_one_read_as_the_default(looked_source, tmp_path):
    from gsrl_jax.data.observe import dataset_render_config

    path, _ = looked_source
    assert dataset_render_config(path) == LOOK
    bare = tmp_path / "robosuite_made.hdf5"
    with DatasetWriter(bare, {"env_name": "Lift", "type": 1, "env_kwargs": {}}) as writer:
        writer.add_demo({"states": np.zeros((1, 3)), "actions": np.zeros((1, 7)), "rewards": np.zeros(1),
                         "dones": np.ones(1), "obs": {"x": np.zeros((1, 1))}, "next_obs": {"x": np.zeros((1, 1))}})
    assert dataset_render_config(bare) == RenderConfig()


def test_re_placed_objects_are_drawn_in_the_dataset_look(lift_env, looked_source):
    path, _ = looked_source
    out = path.with_name("replaced.hdf5")
    rep.build_replacements(path, out, rep.ReplacementConfig(per_state=1, seed=2), env=lift_env, progress=False)
    with RobomimicDataset(out) as ds:
        demo = ds.read_demo(ds.demo_names()[0])
    own = _frames(lift_env, demo["states"], LOOK)
    default = _frames(lift_env, demo["states"], RenderConfig())
    for cam in CAMERAS:
        key = f"{cam}_image"
        np.testing.assert_array_equal(demo["obs"][key], own[key])
        assert np.abs(demo["obs"][key].astype(int) - default[key].astype(int)).max() > 20  # edges differ


def test_training_views_are_drawn_in_the_dataset_look(lift_env, looked_source, tmp_path):
    from gsrl_jax.data.multiview_dataset import MultiviewConfig, build_multiview, load_multiview

    path, states = looked_source
    mv = tmp_path / "mv.hdf5"
    build_multiview(path, mv, MultiviewConfig(num_states=2, num_arc_views=2, image_size=SIZE, chunk=2), env=lift_env,
                    progress=False)
    data = load_multiview(mv)
    assert config_from_look(json.loads(data["render_look"])) == LOOK and data["renderer"] != RENDERER
    own = _frames(lift_env, data["states"], LOOK)
    default = _frames(lift_env, data["states"], RenderConfig())
    for v, cam in enumerate(CAMERAS):  # the task's cameras come first among the views
        np.testing.assert_array_equal(data["rgb"][:, v], own[f"{cam}_image"])
        assert not np.array_equal(data["rgb"][:, v], default[f"{cam}_image"])


def test_the_evaluation_refuses_a_preset_whose_look_is_not_the_datasets(looked_source):
    from experiments.learner_loop import evaluation_look
    from experiments.presets import CPU, apply_overrides

    path, _ = looked_source
    assert evaluation_look(path, apply_overrides(CPU, ["render_look=flat:4"])) == LOOK
    with pytest.raises(ValueError, match="another look"):
        evaluation_look(path, CPU)
