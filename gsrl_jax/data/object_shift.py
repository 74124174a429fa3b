"""New object placements made from recorded ones: an object's Gaussians moved, its label with them.

Why: a set encoder that learns where the cube is from a few demos learns the demos' placements.
On the cpu preset's Lift data, one trained for nothing but the object state read the cube 1.3 cm
off on the demos and 5.5 cm off in its own rollouts. Gaussians are explicit 3D primitives, so a
recorded scene can be edited: the Gaussians around the object's true position move by a random
horizontal offset, and the object-state label moves by the same offset. Every training sample
then shows the cube somewhere the demos never put it, in front of the same arm and table.

This is for perception targets only (object_pretraining): an expert's actions belong to where
the object really was, so a behaviour-cloning batch must not be shifted this way.

Which Gaussians are the object's: those within `radius` of its recorded centre, and no lower
than `floor_margin` under it, so that the table it rests on stays put. What the object hid of
the table stays hidden (a hole where it was), as a rendered new placement would not show.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class ObjectLayout:
    """Where an object's world position and its offsets from the hands sit in `obs/object`."""

    position: tuple[int, int]  # [start, stop) of the object's xyz
    offsets: tuple[tuple[int, int], ...]  # [start, stop) of each (object - hand) xyz


# robosuite's Lift object state: cube_pos (3), cube_quat (4), gripper_to_cube_pos (3)
LAYOUTS = {"lift": ObjectLayout(position=(0, 3), offsets=((7, 10),))}


def layout_for(task: str) -> ObjectLayout:
    if task not in LAYOUTS:
        raise ValueError(f"object shifts know the object layout of {sorted(LAYOUTS)}, not {task!r}")
    return LAYOUTS[task]


def shift_object(key: jax.Array, elements: jax.Array, target: jax.Array, layout: ObjectLayout,
                 max_shift: float, radius: float = 0.035, floor_margin: float = 0.015):
    """One sample: a set (N, F), xyz first (Gaussians, F = 14, whose zero-opacity rows are empty
    slots; or points, F = 6), and its object state (D,) -> both with the object moved by an
    offset uniform in [-max_shift, max_shift]^2 horizontally."""
    start, stop = layout.position
    centre = target[start:stop]
    offset = jnp.concatenate([jax.random.uniform(key, (2,), minval=-max_shift, maxval=max_shift), jnp.zeros(1)])
    xyz = elements[:, :3]
    exists = elements[:, -1] > 0.0 if elements.shape[-1] == 14 else True
    on_object = exists & (jnp.linalg.norm(xyz - centre, axis=-1) < radius) & (xyz[:, 2] > centre[2] - floor_margin)
    moved = elements.at[:, :3].add(jnp.where(on_object[:, None], offset, 0.0).astype(elements.dtype))
    target = target.at[start:stop].add(offset.astype(target.dtype))
    for a, b in layout.offsets:
        target = target.at[a:b].add(offset.astype(target.dtype))
    return moved, target
