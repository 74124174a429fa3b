"""Paper Table IV's encoder variants, as overrides of the encoder and training configurations.

"prediction_depth" is the paper's encoder itself; the others each remove or replace one part.
VARIANTS adds ours: "antialiased" is the paper's encoder trained through anti-aliased splats
(RasterConfig.antialiased, Mip-Splatting's 2D filter), so that the rasterizer's dilation adds no
energy to the renders stage 2 compares with the targets.
"""

from __future__ import annotations

import dataclasses

ABLATIONS = {  # name: (GaussianEncoderConfig overrides, TrainConfig overrides)
    "prediction_depth": ({}, {}),
    "real_depth": ({}, {"real_depth": True}),
    "wo_feat_inp": ({"feat_inp": False}, {}),
    "wo_refine": ({"refine": False}, {}),
}
# A dict value overrides fields of the nested config it names (here TrainConfig.raster).
VARIANTS = {**ABLATIONS, "antialiased": ({}, {"raster": {"antialiased": True}})}


def _replace(config, overrides: dict):
    """`config` with `overrides` applied; a dict value is applied to the nested config there."""
    changes = {name: _replace(getattr(config, name), value) if isinstance(value, dict) else value
               for name, value in overrides.items()}
    return dataclasses.replace(config, **changes)


def ablation_configs(name: str, config, train):
    """(encoder config, train config) of variant `name` built on `config` and `train`."""
    if name not in VARIANTS:
        raise ValueError(f"unknown ablation {name!r}; expected one of {sorted(VARIANTS)}")
    enc_over, train_over = VARIANTS[name]
    return _replace(config, enc_over), _replace(train, train_over)
