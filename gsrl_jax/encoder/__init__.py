"""The generalizable Gaussian encoder: images + cameras -> 3D Gaussians (paper Sec. IV)."""

from gsrl_jax.encoder.model import (
    GaussianEncoderConfig,
    EncoderParams,
    GaussianEncoder,
    encode,
    encode_with_aux,
    init_params,
    subsample,
)

__all__ = [
    "GaussianEncoderConfig",
    "EncoderParams",
    "GaussianEncoder",
    "encode",
    "encode_with_aux",
    "init_params",
    "subsample",
]
