"""Helpers shared by the in-process command-line tests."""

from __future__ import annotations

from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from hksmooth_cli.main import main


def default_affine(spacing=(1.5, 1.0, 2.0), origin=(-10.0, 5.0, 3.0)):
    """An anisotropic, shifted voxel-to-world transform."""
    aff = np.diag(list(spacing) + [1.0])
    aff[:3, 3] = origin
    return aff


def write_nifti(path, data, affine=None, qcode=1, scode=2, cls=nib.Nifti1Image):
    """Write ``data`` as NIfTI with the given (default: :func:`default_affine`) qform and sform."""
    affine = default_affine() if affine is None else affine
    img = cls(np.asarray(data), affine)
    img.set_qform(affine, code=qcode)
    img.set_sform(affine, code=scode)
    img.to_filename(str(path))
    return path


def list_files(d):
    """Sorted file names in a directory (to show nothing was written)."""
    return sorted(p.name for p in Path(d).iterdir())


def run_cli(argv, capsys):
    """``main(argv)`` in process: ``(exit code, stdout, stderr)``."""
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture(autouse=True)
def in_tmp_cwd(tmp_path, monkeypatch):
    """Run every command-line test in its own temporary directory: outputs named
    by default land in the current directory, never in the source tree."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


def two_blocks(shape=(12, 10, 6)):
    """A 3D mask of two disjoint boxes."""
    m = np.zeros(shape, bool)
    m[1:6, 1:8, 1:5] = True
    m[8:11, 2:9, 1:5] = True
    return m


@pytest.fixture
def volume(tmp_path):
    """``(path, data, mask)``: noise around 5 inside :func:`two_blocks`, 0 outside, as ``vol.nii.gz``."""
    rng = np.random.default_rng(20261212)
    m = two_blocks()
    data = np.where(m, 5.0 + rng.standard_normal(m.shape), 0.0).astype(np.float32)
    return write_nifti(tmp_path / "vol.nii.gz", data), data, m
