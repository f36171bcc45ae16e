"""Discretisations: arrays in, sparse matrices out (no Domain here).

* :mod:`~hksmooth.fem.stencil`: finite-difference stencils of voxel graphs
  (6/18/26, mirror ghosts), their CSR assembly and the block layout of the
  matrix-free stencil;
* :mod:`~hksmooth.fem.lattice`: the heat kernel of a voxel stencil on the
  infinite lattice: the effective FWHM it gives and its inverse (the
  calibration of ``fwhm``);
* :mod:`~hksmooth.fem.trifem`: P1 (cotan) stiffness and masses of triangle meshes,
  intrinsic-Delaunay operators;
* :mod:`~hksmooth.fem.tetfem`: P1 stiffness and masses of tetrahedral meshes,
  orientation and quality.
"""
