"""Meshes of masks: mask -> marching cubes -> pytetwild (child process) -> tets.

* :mod:`~hksmooth.meshing.tetrahedralize`: the meshing pipeline and its cache;
* :mod:`~hksmooth.meshing.transfer`: values between the image grid and the mesh;
* :mod:`~hksmooth.meshing.worker`: the child-process script that runs pytetwild.

Arrays in, arrays out: nothing here knows a Domain.
"""
