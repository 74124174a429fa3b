"""split_archive: files packed into bounded parts come back byte for byte, and broken or missing
parts fail before anything is extracted; an encoder checkpoint at the gpu preset's sizes packs
into parts the device tool can carry."""

import json

import numpy as np
import pytest

from gsrl_jax.split_archive import ArchiveError, manifest_path, pack, unpack


def _tree(root, rng):
    files = {"run.json": b'{"a": 1}', "ckpt/7/blob": rng.bytes(10_000), "ckpt/7/meta": b"m" * 5,
             "deep/x/y/z.bin": rng.bytes(3_333), "empty": b""}
    for rel, data in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)
    return files


def test_round_trip_in_bounded_parts(tmp_path):
    rng = np.random.default_rng(0)
    src, out, dest = tmp_path / "src", tmp_path / "out", tmp_path / "dest"
    files = _tree(src, rng)
    manifest = pack([src / f for f in files], src, out, "state", part_bytes=4096)
    sizes = [p.stat().st_size for p in sorted(out.glob("state.[0-9]*"))]
    assert len(sizes) == len(manifest["parts"]) >= 4 and max(sizes) <= 4096
    assert sum(sizes) == manifest["bytes"]
    unpack(out, "state", dest)
    for rel, data in files.items():
        assert (dest / rel).read_bytes() == data, rel
    # A later, shorter pack into the same folder leaves no stale parts behind.
    again = pack([src / "run.json"], src, out, "state", part_bytes=4096)
    assert sorted(p.name for p in out.glob("state.[0-9]*")) == [p["file"] for p in again["parts"]]


def test_broken_parts_fail_before_extraction(tmp_path):
    rng = np.random.default_rng(1)
    src, out = tmp_path / "src", tmp_path / "out"
    files = _tree(src, rng)
    manifest = pack([src / f for f in files], src, out, "state", part_bytes=4096)
    second = out / manifest["parts"][1]["file"]
    good = second.read_bytes()
    second.write_bytes(good[:-1])
    with pytest.raises(ArchiveError, match="has 4095 bytes"):
        unpack(out, "state", tmp_path / "d1")
    second.write_bytes(bytes([good[0] ^ 1]) + good[1:])
    with pytest.raises(ArchiveError, match="SHA-256"):
        unpack(out, "state", tmp_path / "d2")
    second.unlink()
    with pytest.raises(ArchiveError, match="is missing"):
        unpack(out, "state", tmp_path / "d3")
    assert not (tmp_path / "d3" / "run.json").exists()
    with pytest.raises(ArchiveError, match="holds no packed"):
        unpack(tmp_path / "nowhere", "state", tmp_path / "d4")
    manifest_path(out, "state").write_text("{")
    with pytest.raises(ArchiveError, match="not valid JSON"):
        unpack(out, "state", tmp_path / "d5")


def test_bad_arguments(tmp_path):
    (tmp_path / "f").write_bytes(b"x")
    with pytest.raises(ValueError, match="letters, digits"):
        pack([tmp_path / "f"], tmp_path, tmp_path / "o", "a b", 10)
    with pytest.raises(ValueError, match="part_bytes"):
        pack([tmp_path / "f"], tmp_path, tmp_path / "o", "s", 0)
    with pytest.raises(ValueError, match="not under"):
        pack([tmp_path / "f"], tmp_path / "o", tmp_path / "o", "s", 10)
    with pytest.raises(FileNotFoundError):
        pack([tmp_path / "missing"], tmp_path, tmp_path / "o", "s", 10)


def test_gpu_preset_stage1_checkpoint_packs_into_carryable_parts(tmp_path):
    """Stage 1 at 128x128 (gpu preset) trains 2.26M parameters, so its checkpoint holds them and
    Adam's two moments: ~26 MiB, random values here so that orbax's compression cannot shrink
    it. The device tool gives back files of at most 16 MiB, 8 per call."""
    import jax
    import optax
    import orbax.checkpoint as ocp

    from gsrl_jax.encoder.model import DEPTH_MODULES, GaussianEncoderConfig, variables_shape
    from gsrl_jax.encoder.slices import state_files
    from experiments.presets import GPU

    size = GPU.encoder_image_size
    shapes = variables_shape(GaussianEncoderConfig(height=size, width=size, num_gaussians=GPU.num_gaussians))
    rng = np.random.default_rng(0)
    trainable = {k: jax.tree.map(lambda s: rng.standard_normal(s.shape).astype(np.float32), shapes["params"][k])
                 for k in DEPTH_MODULES}
    mu, nu = (jax.tree.map(lambda a: rng.standard_normal(a.shape).astype(np.float32), trainable) for _ in range(2))
    opt_state = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(1e-3)).init(trainable)
    opt_state = (opt_state[0], (opt_state[1][0]._replace(mu=mu, nu=jax.tree.map(np.abs, nu)), opt_state[1][1]))
    work = tmp_path / "work"
    mngr = ocp.CheckpointManager((work / "depth" / "stage1").absolute(),
                                 options=ocp.CheckpointManagerOptions(max_to_keep=2, create=True))
    for step in (100, 200):  # two kept steps: only the newest is carried
        mngr.save(step, args=ocp.args.StandardSave({"trainable": trainable, "opt_state": opt_state}))
    mngr.wait_until_finished()
    mngr.close()
    (work / "run.json").write_text(json.dumps({"x": 1}))
    files = state_files(work)
    assert any("/200/" in str(f) for f in files) and not any("/100/" in str(f) for f in files)
    limit = 16 * 2**20
    manifest = pack(files, work, tmp_path / "out", "enc_state", part_bytes=15 * 2**20)
    sizes = [p["bytes"] for p in manifest["parts"]]
    n_params = sum(int(np.prod(a.shape)) for a in jax.tree.leaves(trainable))
    assert n_params == pytest.approx(2.26e6, rel=0.01)
    assert max(sizes) <= limit and len(sizes) + 1 <= 6  # parts + manifest, room for results and logs
    assert 3 * 4 * n_params * 0.9 < manifest["bytes"] < 3 * 4 * n_params * 1.1
    back = tmp_path / "back"
    unpack(tmp_path / "out", "enc_state", back)
    restored = ocp.CheckpointManager((back / "depth" / "stage1").absolute()).restore(
        200, args=ocp.args.StandardRestore({"trainable": trainable, "opt_state": opt_state}))
    jax.tree.map(np.testing.assert_array_equal, restored["trainable"], trainable)
    jax.tree.map(np.testing.assert_array_equal, restored["opt_state"][1][0].nu, opt_state[1][0].nu)
