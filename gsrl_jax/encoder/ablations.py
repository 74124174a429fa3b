"""Paper Table IV's encoder variants, as overrides of the encoder and training configurations.

"prediction_depth" is the paper's encoder itself; the others each remove or replace one part.
"""

from __future__ import annotations

import dataclasses

ABLATIONS = {  # name: (GaussianEncoderConfig overrides, TrainConfig overrides)
    "prediction_depth": ({}, {}),
    "real_depth": ({}, {"real_depth": True}),
    "wo_feat_inp": ({"feat_inp": False}, {}),
    "wo_refine": ({"refine": False}, {}),
}


def ablation_configs(name: str, config, train):
    """(encoder config, train config) of ablation `name` built on `config` and `train`."""
    if name not in ABLATIONS:
        raise ValueError(f"unknown ablation {name!r}; expected one of {sorted(ABLATIONS)}")
    enc_over, train_over = ABLATIONS[name]
    return dataclasses.replace(config, **enc_over), dataclasses.replace(train, **train_over)
