"""Domains: one class per kind behind the common :class:`Domain` base.

* :mod:`~hksmooth.domains.base`: :class:`Domain` (the constructors, the
  operators a domain hands out) and :class:`Operators`;
* :mod:`~hksmooth.domains.voxel`: :class:`VoxelDomain`, the voxel graph of a mask;
* :mod:`~hksmooth.domains.surface`: :class:`SurfaceDomain`, a triangle surface;
* :mod:`~hksmooth.domains.tet`: :class:`TetDomain`, a tetrahedral mesh;
* :mod:`~hksmooth.domains.graph`: :class:`GraphDomain`, a weighted graph;
* :mod:`~hksmooth.domains.meshcheck`: triangle-mesh validation and repair.
"""

from .base import Domain, Operators
from .graph import GraphDomain
from .surface import SurfaceDomain
from .tet import TetDomain
from .voxel import VoxelDomain, VoxelGrid

__all__ = ["Domain", "Operators", "VoxelDomain", "VoxelGrid", "SurfaceDomain", "TetDomain", "GraphDomain"]
