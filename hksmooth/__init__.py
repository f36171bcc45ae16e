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

import importlib
import logging

from ._version import __version__

#: public name -> the submodule that defines it (imported on first use: ``hksmooth.smooth_image``
#: loads the image smoothing modules, ``hksmooth.smooth_cohort`` Dask, ``hksmooth.report`` matplotlib)
_SOURCES = {
    "analysis.components": "ComponentAnalysis ComponentMismatchError find_components mask_components",
    "analysis.embedding": (
        "heat_kernel_clusters heat_kernel_distance heat_kernel_embedding "
        "heat_series_distance varadhan_distance"
    ),
    "analysis.geodesic": "HeatGeodesicSolver geodesic_distance",
    "analysis.inference": (
        "GLMContrast PermutationResult fdr_bh glm_contrast paired_t paired_test "
        "permutation_test two_sample_t two_sample_test"
    ),
    "analysis.design": "Design design_from_columns load_design parse_contrast",
    "analysis.tfce": "TFCE tfce",
    "analysis.retrieval": (
        "RetrievalCurves adjusted_rand_index bag_distances knn_classify "
        "plot_precision_recall retrieval_precision_recall shape_bags "
        "shape_google_times"
    ),
    "analysis.regression": "DegreeSelection RegressionFit heat_kernel_regression select_degree",
    "analysis.signature": (
        "bag_of_features bof_vocabulary classical_mds default_times hks "
        "mds_stress metric_mds "
        "hks_descriptors hks_distance scale_invariant_hks scaled_hks si_hks_times"
    ),
    "analysis.variance": (
        "Filtration Smoothness effective_smoothness estimate_smoothness "
        "smoothed_noise_variance smoothness_residuals variance_filtration "
        "variance_reduction_ratio"
    ),
    "cohort": "CohortRecord CohortSummary smooth_cohort",
    "domains": "Domain GraphDomain Operators SurfaceDomain TetDomain VoxelDomain VoxelGrid",
    "domains.meshcheck": "MeshError MeshReport MeshWarning check_mesh orient_faces repair_mesh",
    "errors": "ConvergenceError DomainError HKSmoothError InputDataError MemoryBudgetError TruncationError",
    "heat": "fwhm_to_sigma heat_kernel heat_kernel_diagonal heat_trace sigma_to_fwhm",
    "image": "ImageSmoother estimate_fwhm smooth_image",
    "qc": "report",
    "smoothing": "HeatSmoother heat_kernel_smooth",
    "surface": "SurfaceSmoothingInfo smooth_surface",
    "cifti": "StructureSmoothing smooth_cifti",
    "solvers.eigen": "Eigenbasis compute_eigenbasis estimate_n_modes weyl_count",
}
_WHERE = {name: module for module, names in _SOURCES.items() for name in names.split()}
#: subpackages and modules reachable as attributes (``hksmooth.io``, ``hksmooth.datasets``)
_SUBMODULES = frozenset({"analysis", "bandwidth", "cifti", "cohort", "datasets", "domains", "errors", "fem",
                         "heat", "image", "io", "meshing", "qc", "smoothing", "solvers", "surface", "validation"})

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
    "paired_t",
    "paired_test",
    "TFCE",
    "tfce",
    "Design",
    "design_from_columns",
    "load_design",
    "parse_contrast",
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
    "TruncationError",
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
    "metric_mds",
    "mds_stress",
    "geodesic_distance",
    "HeatGeodesicSolver",
    "heat_kernel_embedding",
    "heat_kernel_clusters",
    "heat_kernel_distance",
    "varadhan_distance",
    "heat_series_distance",
    "shape_google_times",
    "shape_bags",
    "bag_distances",
    "knn_classify",
    "retrieval_precision_recall",
    "plot_precision_recall",
    "RetrievalCurves",
    "adjusted_rand_index",
]


def __getattr__(name):
    """A public name, or a submodule, imported on first use (SPEC 1 lazy loading) and then kept."""
    module = _WHERE.get(name)
    if module is not None:
        value = getattr(importlib.import_module(f".{module}", __name__), name)
    elif name in _SUBMODULES:
        value = importlib.import_module(f".{name}", __name__)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__) | _SUBMODULES)
