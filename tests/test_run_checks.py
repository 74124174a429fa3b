"""run.py's file-system guards, without training anything: --out checks, the run folder's lock,
a full disk during a dataset write, and the resume helpers (metrics rows, checkpoint records).

Every case runs in seconds: nothing here compiles physics, an encoder or a learner.
"""

import contextlib
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]

from experiments import crash_points, learner_loop, pipeline
from experiments import run as run_py
from experiments.presets import TINY

from gsrl_jax.data import robomimic_io  # noqa: E402
from gsrl_jax.data.robomimic_io import DatasetWriter  # noqa: E402
from gsrl_jax.io_utils import DiskFullError  # noqa: E402
from gsrl_jax.rl import checkpoint  # noqa: E402

BASE = ["--task", "lift", "--algo", "bcq", "--modality", "points", "--preset", "tiny"]


def _main(capsys, *args) -> tuple[int, str]:
    rc = run_py.main([*BASE, *args])
    return rc, capsys.readouterr().err.strip()


# ------------------------------------------------------------------------------------ --out
def test_out_that_is_a_file(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    rc, err = _main(capsys, "--out", str(tmp_path / "f"))
    assert rc == 2 and err == f"run.py: error: --out {tmp_path / 'f'} is a file, not a folder"
    rc, err = _main(capsys, "--out", str(tmp_path / "f" / "sub"))
    assert rc == 2 and "cannot create the folder" in err and len(err.splitlines()) == 1


@contextlib.contextmanager
def _tmpfs(path: Path, options: str):
    """A small tmpfs at `path` (a real full or read-only file system); skips without root."""
    path.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)],
                             capture_output=True).returncode == 0
    if not mounted:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def test_out_read_only_and_nearly_full(tmp_path, capsys):
    with _tmpfs(tmp_path / "ro", "ro,size=64m") as ro:
        rc, err = _main(capsys, "--out", str(ro / "runs"))
        assert rc == 2 and "cannot create the folder (Read-only file system)" in err, err
        rc, err = _main(capsys, "--out", str(ro))
        assert rc == 2 and err == f"run.py: error: --out {ro} is not writable (Read-only file system)"
    with _tmpfs(tmp_path / "small", "size=4m") as small:
        rc, err = _main(capsys, "--out", str(small))
        assert rc == 2 and "MiB free; a run needs at least 32 MiB" in err and len(err.splitlines()) == 1


# ------------------------------------------------------------------------------------ full disk
def _demo(n=20, size=64):
    obs = {"agentview_image": np.zeros((n, size, size, 3), np.uint8)}
    return {"states": np.zeros((n, 5)), "actions": np.zeros((n, 7)), "rewards": np.zeros(n),
            "dones": np.zeros(n), "obs": obs, "next_obs": obs}


def test_dataset_write_on_a_full_disk(tmp_path):
    with _tmpfs(tmp_path / "disk", "size=2m") as disk:
        out = disk / "demos.hdf5"
        with pytest.raises(DiskFullError) as info:
            with DatasetWriter(out, {"env_name": "Lift"}) as writer:
                for _ in range(20):  # 0.5 MiB each: the fourth does not fit
                    writer.add_demo(_demo())
        message = str(info.value)
        assert message.startswith(f"disk full writing {out}") and "\n" not in message
        assert list(disk.iterdir()) == []  # neither the final file nor a partial one
        assert os.statvfs(disk).f_bfree == os.statvfs(disk).f_blocks  # the space is free again


def test_disk_full_reported_by_hdf5_removes_the_partial(tmp_path, monkeypatch):
    """A failed HDF5 write (here: a flush that reports ENOSPC) ends in one DiskFullError, with
    the partial file removed, even when the free-space check did not see it coming."""
    monkeypatch.setattr(robomimic_io, "_free_bytes", lambda folder: None)
    out = tmp_path / "demos.hdf5"
    calls = []

    def failing_flush(self):
        calls.append(1)
        raise RuntimeError("Unable to flush file's cached information (file write failed: "
                           "errno = 28, error message = 'No space left on device')")

    with pytest.raises(DiskFullError, match="disk full writing"):
        with DatasetWriter(out, {"env_name": "Lift"}) as writer:
            monkeypatch.setattr(type(writer._file), "flush", failing_flush)
            writer.add_demo(_demo(n=2, size=8))
    assert calls and list(tmp_path.iterdir()) == []


def test_run_reports_disk_full_in_one_line(tmp_path, capsys, monkeypatch):
    def full(args):
        raise DiskFullError(f"disk full writing {tmp_path}/x.hdf5 (a demo needs 9.0 MiB, 1.0 MiB free)")

    monkeypatch.setattr(pipeline, "run", full)
    rc, err = _main(capsys, "--out", str(tmp_path))
    assert rc == 2 and err.startswith("run.py: error: disk full writing") and len(err.splitlines()) == 1


# ------------------------------------------------------------------------------------ lock
def _workdir(out: Path) -> Path:
    args = run_py.build_parser().parse_args([*BASE, "--out", str(out)])
    return pipeline.run_dir(args, TINY)


def _complete(workdir: Path) -> None:
    """A results.json that `pipeline.run` takes as this command's finished run."""
    workdir.mkdir(parents=True)
    (workdir / "results.json").write_text(json.dumps(
        {"config": {"preset": dataclasses.asdict(TINY), "dataset_arg": None}, "best_success_rate": 0.5}))


def test_second_run_of_a_folder_gets_one_line(tmp_path, capsys):
    workdir = _workdir(tmp_path)
    _complete(workdir)
    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, os, sys, time\n"
        f"fd = os.open({str(workdir / 'run.lock')!r}, os.O_RDWR | os.O_CREAT)\n"
        "fcntl.flock(fd, fcntl.LOCK_EX); os.write(fd, str(os.getpid()).encode())\n"
        "print('locked', flush=True); time.sleep(600)\n")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        rc, err = _main(capsys, "--out", str(tmp_path))
        assert rc == 2 and err == (f"run.py: error: {workdir} is in use by another run (pid {holder.pid}); "
                                   "wait for it to finish or use another --out")
    finally:
        holder.kill()
        holder.wait()
    # the killed holder's lock file stays on disk, and does not block
    assert (workdir / "run.lock").exists()
    rc = run_py.main([*BASE, "--out", str(tmp_path)])
    assert rc == 0 and "already complete" in capsys.readouterr().out


def test_lock_is_released_when_a_run_fails(tmp_path):
    tmp_path.joinpath("w").mkdir()
    with pytest.raises(RuntimeError):
        with pipeline.RunLock(tmp_path / "w"):
            with pytest.raises(pipeline.RunLockedError):
                with pipeline.RunLock(tmp_path / "w"):
                    pass
            raise RuntimeError("stage failed")
    with pipeline.RunLock(tmp_path / "w"):  # free again
        pass


# ------------------------------------------------------------------------------------ resume helpers
def test_metrics_rows_past_the_resumed_step_are_dropped(tmp_path):
    path = tmp_path / "metrics.csv"
    path.write_text("step,loss\n2,0.5\n4,0.4\n6,0.3\n")
    learner_loop.truncate_metrics(path, 4)
    assert path.read_text().splitlines() == ["step,loss", "2,0.5", "4,0.4"]
    learner_loop.truncate_metrics(path, 4)  # nothing past 4: untouched
    assert path.read_text().splitlines() == ["step,loss", "2,0.5", "4,0.4"]
    learner_loop.truncate_metrics(path, 0)  # a learner that starts over starts a new file
    assert not path.exists()


def test_checkpoint_without_a_record_is_redone(tmp_path):
    """The folder a kill between a checkpoint and its progress record leaves: the rerun resumes
    from the latest checkpoint that has a record, and can save the redone step again."""
    ckpt = tmp_path / "ckpt"
    state = {"w": np.arange(3.0)}
    for step in (2, 4):
        checkpoint.save(ckpt, step, {"w": state["w"] * step})
    assert learner_loop.resume_step(ckpt, {2: {}, 4: {}}) == 4
    assert learner_loop.resume_step(ckpt, {2: {}}) == 2
    assert checkpoint.all_steps(ckpt) == [2]
    checkpoint.save(ckpt, 4, {"w": state["w"] * 40})
    checkpoint.save(ckpt, 4, {"w": state["w"] * 41})  # the same step again replaces it
    np.testing.assert_array_equal(checkpoint.restore(ckpt, state, 4)["w"], state["w"] * 41)
    assert learner_loop.resume_step(ckpt, {}) is None and checkpoint.all_steps(ckpt) == []
    # a save killed mid-write leaves orbax's temporary folder; the next save removes it
    killed = ckpt / "6.orbax-checkpoint-tmp-1734000000000000" / "default"
    killed.mkdir(parents=True)
    (killed / "half").write_bytes(b"\0" * 100)
    checkpoint.save(ckpt, 6, state)
    assert sorted(p.name for p in ckpt.iterdir()) == ["6"]


def test_progress_file_with_one_record_still_resumes():
    old = {"step": 4, "sampler_rng": {"state": 1}, "evaluations": [], "run_key": {}}
    assert list(learner_loop.progress_records(old)) == [4]
    new = {"step": 4, "run_key": {}, "records": {"2": {"step": 2}, "4": {"step": 4}}}
    assert learner_loop.progress_records(new) == {2: {"step": 2}, 4: {"step": 4}}


def test_crash_point_names_are_checked(monkeypatch):
    monkeypatch.setenv("GSRL_JAX_CRASH_AT", "progress@4")
    crash_points.crash_point("progress", 2)
    with pytest.raises(crash_points.InjectedCrash):
        crash_points.crash_point("progress", 4)
    monkeypatch.setenv("GSRL_JAX_CRASH_AT", "progres")
    with pytest.raises(ValueError, match="unknown point 'progres'"):
        crash_points.crash_point("dataset")


def test_restore_keeps_weak_types(tmp_path):
    """A restored state traces to the same programs as the one it was saved from."""
    import jax.numpy as jnp

    state = {"count": jnp.asarray(3.0), "w": jnp.ones(2)}
    assert state["count"].weak_type and not state["w"].weak_type
    checkpoint.save(tmp_path / "ckpt", 1, state)
    restored = checkpoint.restore(tmp_path / "ckpt", state, 1)
    assert restored["count"].weak_type and not restored["w"].weak_type
    assert float(restored["count"]) == 3.0
