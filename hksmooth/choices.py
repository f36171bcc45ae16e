"""The vocabularies of the options (the values each choice-valued argument takes) and of file suffixes.

One place for the library's checks (:mod:`hksmooth.validation`, the domain
classes) and for the command line's ``choices=``, importing nothing, so that
``hksmooth SUBCOMMAND --help`` builds its parser without loading NumPy.
"""

__all__ = [
    "BOUNDARY_CONDITIONS",
    "METHODS",
    "NAN_POLICIES",
    "LAPLACIANS",
    "DEFAULT_LAPLACIAN",
    "FWHM_CONVENTIONS",
    "DETREND_MODES",
    "TAILS",
    "METRICS",
    "BOF_PRESETS",
    "PYVISTA_SUFFIXES",
    "VERTEX_OUTPUT_SUFFIXES",
]

#: boundary conditions of every domain
BOUNDARY_CONDITIONS = ("neumann", "dirichlet")
#: smoothing methods (``'auto'`` picks one of the other two)
METHODS = ("auto", "spectral", "exact")
#: what smoothing does with NaN / Inf values inside the domain: refuse them, or leave
#: their points out of the domain (holes with the boundary condition; images, surfaces, CIFTI)
NAN_POLICIES = ("error", "exclude")
#: stiffness constructions of a surface
LAPLACIANS = ("cotan", "robust", "belkin")
#: the stiffness of ``Domain.from_mesh`` when none is named: the intrinsic Delaunay weights, whose
#: pair with the lumped mass is monotone (positivity, maximum principle, L1 contraction), and which
#: is more accurate than cotan with the consistent mass on fsaverage5 (docs/guide/conventions.md, "Operators: monotone by default")
DEFAULT_LAPLACIAN = "robust"
#: what a FWHM means: the effective smoothness in the flat interior of the domain's grid
#: (what a Gaussian of that FWHM gives, as the lag-1 estimator measures it), or the
#: continuum law ``sigma = FWHM^2 / (16 ln 2)`` whatever the grid
FWHM_CONVENTIONS = ("effective", "continuum")
#: what is removed from each point's time series before a smoothness estimate
DETREND_MODES = ("mean", "linear")
#: alternative hypotheses of the permutation tests
TAILS = ("two-sided", "greater", "less")
#: distances between bags of features: name -> scipy.spatial.distance.cdist metric
METRICS = {"l1": "cityblock", "l2": "euclidean"}

#: bag-of-features parameters of :func:`hksmooth.shape_bags`: hksmooth's defaults and the seed's (see
#: hksmooth.analysis.retrieval); descriptor times ``shape_google_times(n_times, t0=t0, alpha=alpha)``
BOF_PRESETS = {
    "hksmooth": {"n_words": 32, "t0": 10.0, "alpha": 1.32, "n_times": 6, "reference_area": 1000.0,
                 "normalize": True, "n_init": 1},
    "seed": {"n_words": 10, "t0": 10.0, "alpha": 1.32, "n_times": 6, "reference_area": None,
             "normalize": False, "n_init": 10},
}

#: mesh file suffixes read and written by pyvista
PYVISTA_SUFFIXES = (".vtk", ".vtp", ".ply", ".obj", ".stl")
#: suffixes to which per-vertex results can be written
VERTEX_OUTPUT_SUFFIXES = (".gii", ".vtk", ".vtp", ".npy", ".csv", ".tsv", ".txt", ".mgh", ".mgz")
