"""Physical grains (Sections 2-3.1): micro-CT stacks, synthetic stacks, particle-size distributions, lab bulk density.

:mod:`~jamjax.physical.ct` segments a stack into grain envelopes, :mod:`~jamjax.physical.psd` sizes them by
eqn (4) and selects a PSD-matched set, :mod:`~jamjax.physical.lab` reduces ASTM D7481 measurements, and
:mod:`~jamjax.physical.synthetic` writes stacks with a known answer.
"""

from __future__ import annotations

from jamjax.physical.ct import (
    CTStack,
    FileVoxelSize,
    Segmentation,
    VoxelSizeError,
    bpm_library,
    envelope_library,
    load_envelopes,
    read_stack,
    resample_to_isotropic,
    save_envelopes,
    segment_stack,
    segmentation_figure,
    voxel_size_from_tiff,
    write_stack,
)
from jamjax.physical.lab import bed_height_figure, bed_height_from_image, bulk_density, combine_trials, read_trials_csv
from jamjax.physical.psd import ExperimentalPSD, greedy_psd_match, lognormal_psd, plot_psd, read_psd_csv, sampling_check
from jamjax.physical.synthetic import SyntheticStack, synthetic_stack

__all__ = [
    "CTStack",
    "read_stack",
    "write_stack",
    "voxel_size_from_tiff",
    "FileVoxelSize",
    "VoxelSizeError",
    "resample_to_isotropic",
    "segment_stack",
    "Segmentation",
    "segmentation_figure",
    "envelope_library",
    "bpm_library",
    "save_envelopes",
    "load_envelopes",
    "ExperimentalPSD",
    "read_psd_csv",
    "lognormal_psd",
    "greedy_psd_match",
    "sampling_check",
    "plot_psd",
    "bulk_density",
    "combine_trials",
    "read_trials_csv",
    "bed_height_from_image",
    "bed_height_figure",
    "synthetic_stack",
    "SyntheticStack",
]
