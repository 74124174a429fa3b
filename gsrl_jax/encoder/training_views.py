"""The encoder's view of multi-view training data, independent of who produced it.

Input is a plain dict of numpy arrays (the data stage writes it; `synthetic.make_multiview`
makes one for tests):
  rgb (S, V, H, W, 3) uint8, depth (S, V, H, W) float32 metres (<= 0 or non-finite = no surface),
  K (S, V, 3, 3), world_to_cam (S, V, 4, 4) OpenCV convention, is_hand (V,) bool.
Training draws a target view and its two nearest source views among the non-hand views of a
state (paper Sec. IV-A); hand views train the hand-camera depth net.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

KEYS = ("rgb", "depth", "K", "world_to_cam", "is_hand")


def load_multiview(path: str | Path) -> dict[str, np.ndarray]:
    """Read the dict from .npz or .h5/.hdf5 (datasets named as in KEYS, at the file's root)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"multi-view file {path} does not exist")
    if path.suffix == ".npz":
        with np.load(path) as f:
            missing = [k for k in KEYS if k not in f]
            if missing:
                raise KeyError(f"{path} lacks arrays {missing}; expected {KEYS}")
            return {k: f[k] for k in KEYS}
    if path.suffix in (".h5", ".hdf5"):
        import h5py

        with h5py.File(path, "r") as f:
            missing = [k for k in KEYS if k not in f]
            if missing:
                raise KeyError(f"{path} lacks datasets {missing}; expected {KEYS}")
            return {k: f[k][()] for k in KEYS}
    raise ValueError(f"unknown multi-view file type {path.suffix!r}; expected .npz, .h5 or .hdf5")


def holdout_size(num_states: int, holdout_fraction: float) -> int:
    """How many of the last states `MultiViewData.split` holds out: ceil(f * S), at least one."""
    if not 0.0 <= holdout_fraction < 1.0:
        raise ValueError(f"holdout_fraction must lie in [0, 1), got {holdout_fraction}")
    n_hold = max(1, int(np.ceil(holdout_fraction * num_states)))
    if n_hold >= num_states:
        raise ValueError(f"holdout_fraction={holdout_fraction} leaves no training states of {num_states}")
    return n_hold


@dataclasses.dataclass
class MultiViewData:
    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    world_to_cam: np.ndarray
    is_hand: np.ndarray

    @classmethod
    def from_dict(cls, d: dict) -> "MultiViewData":
        missing = [k for k in KEYS if k not in d]
        if missing:
            raise KeyError(f"multi-view dict lacks {missing}; expected keys {KEYS}")
        rgb, depth = np.asarray(d["rgb"]), np.asarray(d["depth"], np.float32)
        if rgb.ndim != 5 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be (S, V, H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        s, v, h, w, _ = rgb.shape
        checks = {"depth": (depth, (s, v, h, w)), "K": (np.asarray(d["K"]), (s, v, 3, 3)),
                  "world_to_cam": (np.asarray(d["world_to_cam"]), (s, v, 4, 4)),
                  "is_hand": (np.asarray(d["is_hand"]), (v,))}
        for name, (arr, shape) in checks.items():
            if arr.shape != shape:
                raise ValueError(f"{name} has shape {arr.shape}; expected {shape} to match rgb {rgb.shape}")
        is_hand = np.asarray(d["is_hand"], bool)
        if (~is_hand).sum() < 3:
            raise ValueError(f"need >= 3 non-hand views (target + 2 sources), got {(~is_hand).sum()}")
        return cls(rgb, depth, np.asarray(d["K"], np.float32),
                   np.asarray(d["world_to_cam"], np.float32), is_hand)

    @property
    def num_states(self) -> int:
        return self.rgb.shape[0]

    @property
    def image_size(self) -> tuple[int, int]:
        return self.rgb.shape[2], self.rgb.shape[3]

    @property
    def global_views(self) -> np.ndarray:
        return np.flatnonzero(~self.is_hand)

    @property
    def hand_views(self) -> np.ndarray:
        return np.flatnonzero(self.is_hand)

    def depth_range(self, margin: float = 1.25) -> tuple[float, float]:
        """(depth_min, depth_max) over valid pixels, widened by `margin` (eq. 6's D_max)."""
        valid = self.depth[np.isfinite(self.depth) & (self.depth > 0)]
        if valid.size == 0:
            raise ValueError("depth has no valid (finite, > 0) pixels")
        return float(valid.min() / margin), float(valid.max() * margin)

    def split(self, holdout_fraction: float) -> tuple["MultiViewData", "MultiViewData"]:
        """(train, held-out) by state: the last ceil(f * S) states are never trained on."""
        cut = self.num_states - holdout_size(self.num_states, holdout_fraction)
        return self.take_states(slice(0, cut)), self.take_states(slice(cut, None))

    def nearest_views(self, state: int, view: int, k: int) -> np.ndarray:
        """The k non-hand views closest to `view` (camera-centre distance + viewing angle)."""
        w2c = self.world_to_cam[state].astype(np.float64)
        pos = np.stack([-m[:3, :3].T @ m[:3, 3] for m in w2c])
        axis = w2c[:, 2, :3]
        cand = self.global_views[self.global_views != view]
        dist = np.linalg.norm(pos[cand] - pos[view], axis=-1)
        scale = np.mean(np.linalg.norm(pos[self.global_views][:, None] - pos[self.global_views][None], axis=-1))
        cost = dist + scale * (1.0 - axis[cand] @ axis[view])
        return cand[np.argsort(cost, kind="stable")[:k]]

    def take_states(self, states) -> "MultiViewData":
        """The same views of the given states only (an index array or slice)."""
        return MultiViewData(self.rgb[states], self.depth[states], self.K[states], self.world_to_cam[states],
                             self.is_hand)

    def _views(self, s, views):
        return {"rgb": self.rgb[s, views], "depth": self.depth[s, views], "K": self.K[s, views],
                "world_to_cam": self.world_to_cam[s, views]}

    def stage1_batch(self, rng: np.random.Generator, batch: int) -> dict[str, np.ndarray]:
        """Stereo pairs (a view + its nearest) and, if present, one hand view per sample."""
        out = []
        for _ in range(batch):
            s = rng.integers(self.num_states)
            i = rng.choice(self.global_views)
            pair = np.array([i, self.nearest_views(s, i, 1)[0]])
            item = {f"pair_{k}": v for k, v in self._views(s, pair).items()}
            if self.hand_views.size:
                hv = np.array([rng.choice(self.hand_views)])
                item.update({f"hand_{k}": v for k, v in self._views(s, hv).items()})
            out.append(item)
        return {k: np.stack([o[k] for o in out]) for k in out[0]}

    def stage2_item(self, s: int, t: int) -> dict[str, np.ndarray]:
        src = self.nearest_views(s, t, 2)
        item = {f"src_{k}": v for k, v in self._views(s, src).items()}
        item.update({f"tgt_{k}": v for k, v in self._views(s, np.array(t)).items()})
        return item

    def stage2_batch(self, rng: np.random.Generator, batch: int) -> dict[str, np.ndarray]:
        """Target view + its two nearest source views, per sample (paper Sec. IV-A)."""
        items = [self.stage2_item(rng.integers(self.num_states), rng.choice(self.global_views))
                 for _ in range(batch)]
        return {k: np.stack([o[k] for o in items]) for k in items[0]}

    def eval_items(self, max_items: int | None = None) -> list[tuple[int, int]]:
        """Every (state, target view) pair, in a fixed order (optionally the first max_items)."""
        pairs = [(s, t) for s in range(self.num_states) for t in self.global_views]
        return pairs if max_items is None else pairs[:max_items]
