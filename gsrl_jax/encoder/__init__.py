"""The generalizable Gaussian encoder: images + cameras -> 3D Gaussians (paper Sec. IV)."""

from gsrl_jax.encoder.model import (
    EncoderConfig,
    EncoderParams,
    GaussianEncoder,
    encode,
    encode_with_aux,
    init_params,
    subsample,
)

__all__ = [
    "EncoderConfig",
    "EncoderParams",
    "GaussianEncoder",
    "encode",
    "encode_with_aux",
    "init_params",
    "subsample",
]
