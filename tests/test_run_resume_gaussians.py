"""Resume with the Gaussians modality (run.py's default): a run crashed after its encoder, rerun
and crashed after its encoded dataset, then rerun to the end, makes neither product again.

The tiny preset with BCQ, in this process (each program compiles once); the points modality's
crash windows are tests/test_run_resume.py's.
"""

import json
from pathlib import Path

import os

import pytest

ROOT = Path(__file__).resolve().parents[1]
# pytest puts this folder (no __init__.py) on sys.path, so the sibling module imports as is
from test_run_resume import _main as _main_points, _stamp

# Three Gaussians runs with their encoder compiles (~8 min on 2 cores): opt-in, beside the
# points cases of test_run_resume.py; tests/test_run_gpu_fast.py runs the Gaussians path end to end.
pytestmark = pytest.mark.skipif(os.environ.get("GSRL_JAX_ALL_RESUME_CASES") != "1",
                                reason="set GSRL_JAX_ALL_RESUME_CASES=1 to run the Gaussians resume case")

ARGS = ["--task", "lift", "--algo", "bcq", "--modality", "gaussians", "--preset", "tiny"]
WORKDIR = "lift_bcq_gaussians_seed0_tiny"


def _main(out: Path, crash: str | None = None) -> str:
    return _main_points(out, crash, args=ARGS)


def _encoder_files(out: Path) -> dict[str, tuple[int, int]]:
    (root,) = (out / "cache" / "encoders").iterdir()
    return {str(p.relative_to(root)): _stamp(p) for p in root.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def crashed(tmp_path_factory):
    out = tmp_path_factory.mktemp("gaussians_crashed")
    printed = [_main(out, "encoder")]
    encoder = _encoder_files(out)
    assert any(name.startswith("encoder/") for name in encoder)
    printed.append(_main(out, "encode_dataset"))
    encoded = _stamp(out / WORKDIR / "encoded_dataset.hdf5")
    printed.append(_main(out))
    return out, printed, encoder, encoded


def test_products_are_not_made_again(crashed):
    out, printed, encoder, encoded = crashed
    results = json.loads((out / WORKDIR / "results.json").read_text())
    assert results["timings_s"]["processes"] == 3 and [e["step"] for e in results["evaluations"]] == [2, 4]
    assert _encoder_files(out) == encoder  # the encoder (and its multi-view data) is loaded
    assert _stamp(out / WORKDIR / "encoded_dataset.hdf5") == encoded
    assert "resumed learner" not in printed[2]  # no learner checkpoint before the last process
