"""hksmooth: heat-kernel smoothing on irregular domains.

Conventions (see the README): stiffness ``C`` (PSD) and mass ``A`` (SPD),
``C psi = lambda A psi`` with ascending ``lambda >= 0`` and
``Psi.T A Psi = I``; inner products are mass-weighted; ``sigma`` is diffusion
time in length^2 and ``FWHM = 4 sqrt(sigma ln 2)``.

Layout (data flow): ``io`` (files) -> ``fem`` (discretisations) and
``meshing`` (tet meshes of masks) -> ``domains`` (one class per kind of
domain, owning its operators) -> ``solvers`` (eigenbases, Chebyshev action of
the heat semigroup) -> ``smoothing`` / ``image`` -> ``analysis`` -> ``qc``
(self-contained HTML quality-control reports, ``hksmooth.report``).
"""

import logging

from ._version import __version__
from . import datasets
from .analysis.components import ComponentAnalysis, ComponentMismatchError, find_components, mask_components
from .analysis.embedding import heat_kernel_clusters, heat_kernel_distance, heat_kernel_embedding, varadhan_distance
from .analysis.geodesic import HeatGeodesicSolver, geodesic_distance
from .analysis.inference import (
    GLMContrast,
    PermutationResult,
    fdr_bh,
    glm_contrast,
    permutation_test,
    two_sample_t,
    two_sample_test,
)
from .analysis.retrieval import (
    RetrievalCurves,
    adjusted_rand_index,
    bag_distances,
    knn_classify,
    plot_precision_recall,
    retrieval_precision_recall,
    shape_bags,
    shape_google_times,
)
from .analysis.regression import DegreeSelection, RegressionFit, heat_kernel_regression, select_degree
from .analysis.signature import (
    bag_of_features,
    bof_vocabulary,
    classical_mds,
    default_times,
    hks,
    hks_descriptors,
    hks_distance,
    scale_invariant_hks,
    scaled_hks,
    si_hks_times,
)
from .analysis.variance import (
    Filtration,
    Smoothness,
    effective_smoothness,
    estimate_smoothness,
    smoothed_noise_variance,
    smoothness_residuals,
    variance_filtration,
    variance_reduction_ratio,
)
from .cohort import CohortRecord, CohortSummary, smooth_cohort
from .domains import Domain, GraphDomain, Operators, SurfaceDomain, TetDomain, VoxelDomain, VoxelGrid
from .domains.meshcheck import MeshError, MeshReport, MeshWarning, check_mesh, orient_faces, repair_mesh
from .errors import (
    ConvergenceError,
    DomainError,
    HKSmoothError,
    InputDataError,
    MemoryBudgetError,
)
from .heat import fwhm_to_sigma, heat_kernel, heat_kernel_diagonal, heat_trace, sigma_to_fwhm
from .image import ImageSmoother, estimate_fwhm, smooth_image
from .qc import report
from .smoothing import HeatSmoother, heat_kernel_smooth
from .surface import SurfaceSmoothingInfo, smooth_surface
from .cifti import StructureSmoothing, smooth_cifti
from .solvers.eigen import Eigenbasis, compute_eigenbasis, estimate_n_modes, weyl_count

logging.getLogger(__name__).addHandler(logging.NullHandler())

__all__ = [
    "__version__",
    "heat_kernel_regression",
    "select_degree",
    "RegressionFit",
    "DegreeSelection",
    "smoothed_noise_variance",
    "variance_reduction_ratio",
    "effective_smoothness",
    "estimate_smoothness",
    "smoothness_residuals",
    "estimate_fwhm",
    "Smoothness",
    "two_sample_t",
    "glm_contrast",
    "GLMContrast",
    "permutation_test",
    "two_sample_test",
    "PermutationResult",
    "fdr_bh",
    "variance_filtration",
    "Filtration",
    "find_components",
    "mask_components",
    "ComponentAnalysis",
    "ComponentMismatchError",
    "Domain",
    "VoxelDomain",
    "SurfaceDomain",
    "TetDomain",
    "GraphDomain",
    "Operators",
    "VoxelGrid",
    "Eigenbasis",
    "compute_eigenbasis",
    "estimate_n_modes",
    "weyl_count",
    "heat_kernel_smooth",
    "HeatSmoother",
    "smooth_surface",
    "SurfaceSmoothingInfo",
    "smooth_cifti",
    "StructureSmoothing",
    "smooth_image",
    "report",
    "ImageSmoother",
    "smooth_cohort",
    "CohortSummary",
    "CohortRecord",
    "heat_kernel",
    "heat_kernel_diagonal",
    "heat_trace",
    "fwhm_to_sigma",
    "sigma_to_fwhm",
    "HKSmoothError",
    "DomainError",
    "InputDataError",
    "MemoryBudgetError",
    "ConvergenceError",
    "check_mesh",
    "repair_mesh",
    "orient_faces",
    "MeshReport",
    "MeshError",
    "MeshWarning",
    "hks",
    "scaled_hks",
    "default_times",
    "hks_distance",
    "scale_invariant_hks",
    "si_hks_times",
    "hks_descriptors",
    "bof_vocabulary",
    "bag_of_features",
    "classical_mds",
    "geodesic_distance",
    "HeatGeodesicSolver",
    "heat_kernel_embedding",
    "heat_kernel_clusters",
    "heat_kernel_distance",
    "varadhan_distance",
    "shape_google_times",
    "shape_bags",
    "bag_distances",
    "knn_classify",
    "retrieval_precision_recall",
    "plot_precision_recall",
    "RetrievalCurves",
    "adjusted_rand_index",
]
