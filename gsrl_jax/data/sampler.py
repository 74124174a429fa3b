"""Offline-RL batch sampler over a robomimic hdf5 file, with a bounded memory footprint.

A sample is a window of `seq_length` consecutive steps of one demo starting at any step; windows
that run past the end repeat the last step (robomimic SequenceDataset, pad_seq_length=True).
seq_length 1 gives plain transitions (B, ...); seq_length T gives (B, T, ...) for IRIS.

Memory: next_obs[t] equals obs[t + 1] in robomimic files (dataset_states_to_obs sets
obs <- next_obs after each step), so a demo is held as its L observations plus the final
next_obs. When the requested keys of the selected demos fit `memory_budget_bytes` they are loaded
once; otherwise every batch is read from the file, so memory stays at one batch. Images stay
uint8 numpy until the batch is formed; move it to the device (and apply a modality transform)
inside the learner's jit.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Iterator, Sequence

import numpy as np

from gsrl_jax.data.robomimic_io import DatasetError, RobomimicDataset, require_obs
from gsrl_jax.types import Batch


@dataclass(frozen=True)
class SamplerConfig:
    batch_size: int = 100  # paper Sec. V-A (voxels: 32)
    seq_length: int = 1  # IRIS: 10 (robomimic iris config, actor horizon 10)
    filter_key: str | None = "train"  # robomimic's mask/train
    memory_budget_bytes: int = 4 << 30
    seed: int = 0

    def __post_init__(self):
        if self.batch_size <= 0 or self.seq_length <= 0:
            raise ValueError(f"batch_size and seq_length must be positive, got "
                             f"{self.batch_size}, {self.seq_length}")


class OfflineSampler:
    """`task`, when given, must be the file's task (RobomimicDataset.check_task), so that a
    file of another task with the same keys is refused rather than learned from."""

    def __init__(self, dataset: RobomimicDataset | str | os.PathLike, obs_keys: Sequence[str],
                 config: SamplerConfig = SamplerConfig(), task: str | None = None):
        self.dataset = dataset if isinstance(dataset, RobomimicDataset) else RobomimicDataset(dataset)
        self.obs_keys = tuple(obs_keys)
        self.config = config
        if task is not None:
            self.dataset.check_task(task)
        require_obs(self.dataset, self.obs_keys, "obs")
        names = self.dataset.demo_names(config.filter_key)
        if not names:
            raise DatasetError(f"{self.dataset.path}: filter {config.filter_key!r} selects no demos")
        self.names = names
        self.lengths = np.array([self.dataset.demos[n].length for n in names], np.int64)
        # one entry per start step of every demo (robomimic indexes every step equally)
        self._demo_of = np.repeat(np.arange(len(names)), self.lengths)
        self._start_of = np.concatenate([np.arange(n) for n in self.lengths])
        self._rng = np.random.default_rng(config.seed)
        self.resident_bytes = self._bytes_needed()
        self.in_memory = bool(self.resident_bytes <= config.memory_budget_bytes)
        self._cache = [self._load(n) for n in names] if self.in_memory else None

    def __len__(self) -> int:
        return int(self._demo_of.size)

    def rng_state(self) -> dict:
        """The draw generator's state (JSON-serializable), so a resumed run draws the batches
        the uninterrupted one would have."""
        return self._rng.bit_generator.state

    def set_rng_state(self, state: dict) -> None:
        """Continue drawing from a state `rng_state` returned."""
        self._rng.bit_generator.state = state

    def resident_demos(self) -> list[dict]:
        """The selected demos as loaded, in `names` order: per demo {"frames": {key: (L + 1, ...)},
        "actions", "rewards", "dones"}. Only an in-memory sampler holds them."""
        if not self.in_memory:
            raise ValueError(f"{self.dataset.path}: the selected demos need {self.resident_bytes / 2**30:.2f} GiB, "
                             f"over the sampler's memory budget of {self.config.memory_budget_bytes / 2**30:.2f} "
                             "GiB, so they are read per batch and not held in memory")
        return self._cache

    def _bytes_needed(self) -> int:
        total = 0
        for name, length in zip(self.names, self.lengths):
            shapes = self.dataset.demos[name].shapes
            for key in self.obs_keys:
                shape = shapes[f"obs/{key}"]
                dtype = self.dataset.dtype(name, f"obs/{key}")
                total += (length + 1) * int(np.prod(shape[1:])) * dtype.itemsize
            total += length * int(np.prod(shapes["actions"][1:])) * 4 * 3
        return total

    def _final_next_obs(self, name: str, key: str) -> np.ndarray:
        info = self.dataset.demos[name]
        if key in info.next_obs_keys:
            return self.dataset.read(name, f"next_obs/{key}", slice(info.length - 1, info.length))
        # no next_obs stored: robomimic's own fallback is to repeat the last observation
        return self.dataset.read(name, f"obs/{key}", slice(info.length - 1, info.length))

    def _load(self, name: str) -> dict:
        frames = {k: np.concatenate([self.dataset.read(name, f"obs/{k}"),
                                     self._final_next_obs(name, k)]) for k in self.obs_keys}
        return {
            "frames": frames,
            "actions": self.dataset.read(name, "actions").astype(np.float32),
            "rewards": self.dataset.read(name, "rewards").astype(np.float32),
            "dones": self.dataset.read(name, "dones").astype(np.float32),
        }

    def _window(self, demo: int, start: int) -> np.ndarray:
        steps = start + np.arange(self.config.seq_length)
        return np.minimum(steps, self.lengths[demo] - 1)

    def _gather(self, demo: int, steps: np.ndarray) -> tuple[dict, dict, dict]:
        """(obs frames at steps, next-obs frames at steps + 1, per-step arrays) of one demo."""
        if self.in_memory:
            d = self._cache[demo]
            obs = {k: v[steps] for k, v in d["frames"].items()}
            nxt = {k: v[steps + 1] for k, v in d["frames"].items()}
            rest = {k: d[k][steps] for k in ("actions", "rewards", "dones")}
            return obs, nxt, rest
        name = self.names[demo]
        need = np.unique(np.concatenate([steps, steps + 1]))
        length = int(self.lengths[demo])
        in_file = need[need < length]
        obs, nxt = {}, {}
        for key in self.obs_keys:
            rows = self.dataset.read(name, f"obs/{key}", in_file)  # h5py wants increasing indices
            if need[-1] >= length:
                rows = np.concatenate([rows, self._final_next_obs(name, key)])
            lookup = np.searchsorted(need, steps)
            obs[key] = rows[lookup]
            nxt[key] = rows[np.searchsorted(need, steps + 1)]
        unique_steps = np.unique(steps)
        rest = {}
        for key in ("actions", "rewards", "dones"):
            rows = self.dataset.read(name, key, unique_steps).astype(np.float32)
            rest[key] = rows[np.searchsorted(unique_steps, steps)]
        return obs, nxt, rest

    def sample(self, batch_size: int | None = None) -> Batch:
        """One batch of numpy arrays; leaves are (B, ...) or (B, T, ...) when seq_length > 1."""
        size = batch_size or self.config.batch_size
        picks = self._rng.integers(0, len(self), size)
        parts = [self._gather(self._demo_of[p], self._window(self._demo_of[p], self._start_of[p]))
                 for p in picks]
        squeeze = self.config.seq_length == 1

        def stack(items):
            out = np.stack(items)
            return out[:, 0] if squeeze else out

        obs = {k: stack([p[0][k] for p in parts]) for k in self.obs_keys}
        nxt = {k: stack([p[1][k] for p in parts]) for k in self.obs_keys}
        return Batch(
            obs=obs,
            actions=stack([p[2]["actions"] for p in parts]),
            rewards=stack([p[2]["rewards"] for p in parts]),
            next_obs=nxt,
            dones=stack([p[2]["dones"] for p in parts]),
        )

    def __iter__(self) -> Iterator[Batch]:
        while True:
            yield self.sample()
