"""Demonstrations and observations: robomimic hdf5 I/O (`robomimic_io`), scripted experts
(`experts`), batched generation in the MJX port (`generate`), multi-view encoder data
(`multiview_dataset`), the four observation modalities (`modalities`) and the offline-RL sampler
(`sampler`)."""
