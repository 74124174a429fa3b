"""The package imports, the pinned stack works together, and the CLI rejects bad input."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
RUN = [sys.executable, str(ROOT / "experiments" / "run.py")]


def test_package_imports():
    import gsrl_jax
    import gsrl_jax.camera  # noqa: F401
    import gsrl_jax.types  # noqa: F401

    assert gsrl_jax.__version__


def test_cpu_fusion_flag_in_effect():
    from gsrl_jax import _xla_env

    assert _xla_env.jaxlib_knows_flag(), "this test expects the pinned CPU jaxlib (< 0.11)"
    assert _xla_env.CPU_FUSION_FLAG in os.environ["XLA_FLAGS"]
    assert _xla_env.cpu_fusion_flag_in_effect(), "a jax backend started before gsrl_jax set XLA_FLAGS"
    # A fresh interpreter that imports only the package gets the flag too.
    out = subprocess.run(
        [sys.executable, "-c", "import gsrl_jax, os, jax; jax.devices(); "
         "from gsrl_jax import _xla_env; print(os.environ['XLA_FLAGS'], _xla_env.cpu_fusion_flag_in_effect())"],
        capture_output=True, text=True, check=True, env={k: v for k, v in os.environ.items() if k != "XLA_FLAGS"},
    )
    assert out.stdout.split() == [_xla_env.CPU_FUSION_FLAG, "True"]


def test_pinned_versions():
    from importlib.metadata import version

    assert version("mujoco") == "3.9.0"
    assert version("mujoco-mjx") == "3.9.0"
    assert version("robosuite") == "1.5.1"
    assert version("numpy").startswith("2.")


def test_robosuite_makes_lift_with_osc_pose():
    import robosuite as suite
    from robosuite.controllers import load_composite_controller_config

    config = load_composite_controller_config(controller="BASIC", robot="Panda")
    assert config["body_parts"]["right"]["type"] == "OSC_POSE"
    env = suite.make(
        "Lift", robots="Panda", controller_configs=config, has_renderer=False,
        has_offscreen_renderer=False, use_camera_obs=False,
    )
    obs = env.reset()
    eef0 = obs["robot0_eef_pos"].copy()
    for _ in range(5):  # push the end effector up: OSC_POSE must move it
        obs, *_ = env.step(np.array([0, 0, 1.0, 0, 0, 0, -1.0]))
    assert obs["robot0_eef_pos"][2] > eef0[2] + 0.005
    env.close()


def test_mjx_put_model_on_tiny_model():
    import jax
    import mujoco
    from mujoco import mjx

    xml = """<mujoco><worldbody><geom type="plane" size="1 1 .1"/>
    <body pos="0 0 1"><freejoint/><geom type="box" size=".1 .1 .1"/></body></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    mx = mjx.put_model(m)
    dx = mjx.make_data(mx)
    step = jax.jit(lambda d: mjx.step(mx, d))
    for _ in range(20):
        dx = step(dx)
    d = mujoco.MjData(m)
    for _ in range(20):
        mujoco.mj_step(m, d)
    np.testing.assert_allclose(np.asarray(dx.qpos), d.qpos, atol=1e-4)
    assert float(dx.qpos[2]) < 1.0  # it fell


@pytest.mark.parametrize(
    "args, message",
    [
        (["--task", "pour", "--algo", "iris"], "invalid choice: 'pour'"),
        (["--task", "lift", "--algo", "sac"], "invalid choice: 'sac'"),
        (["--task", "lift", "--algo", "iql", "--modality", "depth"], "invalid choice: 'depth'"),
        (["--task", "lift", "--algo", "iql", "--preset", "tpu"], "invalid choice: 'tpu'"),
        (["--task", "lift", "--algo", "iql", "--seed", "-3"], "non-negative integer"),
        (["--algo", "iql"], "--task"),
        (["--task", "lift", "--algo", "iql", "--dataset", "/nonexistent.hdf5"], "is not a file"),
    ],
)
def test_cli_rejects_bad_arguments(args, message):
    out = subprocess.run(RUN + args, capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 2, out.stderr
    assert message in out.stderr


def test_cli_help_names_every_choice():
    out = subprocess.run(RUN + ["--help"], capture_output=True, text=True, cwd=ROOT, check=True)
    for word in ("lift", "transport", "bcq", "iris", "gaussians", "voxels", "--preset", "--out", "--seed"):
        assert word in out.stdout


def test_cli_names_the_missing_stage(monkeypatch, capsys):
    from experiments import run

    monkeypatch.setattr(run, "STAGE_MODULES", (("sim (MJX task)", "gsrl_jax.no_such_stage"),))
    assert run.main(["--task", "lift", "--algo", "iris"]) == 3
    err = capsys.readouterr().err
    assert "stage 'sim (MJX task)' is not implemented yet" in err and "nothing was run" in err


def test_bootstrap_run_keeps_the_readme_defaults():
    import importlib.util

    spec = importlib.util.spec_from_file_location("bootstrap", Path(__file__).resolve().parents[1] / "bootstrap.py")
    bootstrap = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bootstrap)
    assert bootstrap.run_arguments([]) == ["--task", "lift", "--algo", "iris", "--preset", "cpu"]
    args = bootstrap.run_arguments(["--out", "runs", "--algo=bcq"])
    assert args == ["--out", "runs", "--algo=bcq", "--task", "lift", "--preset", "cpu"]
    assert bootstrap.run_arguments(["--task", "can", "--preset", "gpu", "--algo", "iql"]) == \
        ["--task", "can", "--preset", "gpu", "--algo", "iql"]
    assert bootstrap.run_arguments(["--help"]) == ["--help"]
