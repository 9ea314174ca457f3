"""Spherical Attribute Images (thesis ch. 4): the fit of the 2-simplex mesh onto each
specimen (:mod:`~fowljax.sai.fit`) and what is done with the SAIs (:mod:`~fowljax.sai.reconstruct`:
inverse mapping, matching, interpolation)."""

from .fit import (METHODS as METHODS, SUMMARY_COLUMNS as SUMMARY_COLUMNS,
                  FitCoverage as FitCoverage, SaiFit as SaiFit, angle_colors as angle_colors,
                  convergence_picture as convergence_picture, fit_coverage as fit_coverage,
                  fit_sais as fit_sais, node_mesh as node_mesh,
                  settings_method as settings_method,
                  write_sai_outputs as write_sai_outputs)
from .reconstruct import (FRAMES as FRAMES, Reconstruction as Reconstruction,
                          interpolate as interpolate, interpolate_files as interpolate_files,
                          match_all as match_all, match_files as match_files,
                          match_fits as match_fits, match_result as match_result,
                          read_sai as read_sai, reconstruct as reconstruct,
                          reconstruct_file as reconstruct_file,
                          save_reconstruction as save_reconstruction)
