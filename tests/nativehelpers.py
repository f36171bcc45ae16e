"""The tests of the compiled kernels (``hksmooth_native``) need them built.

Without a C compiler the package falls back to its NumPy/scipy twins and a
module of these tests skips; on CI (``CI=true``) a missing build is a failure.
"""

from __future__ import annotations

import os

import pytest

ON_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def require_compiled(module, name: str, what: str) -> None:
    """Skip the calling test module where ``module`` (``hksmooth_native.name``) is ``None``; raise on CI."""
    if module is not None:
        return
    if ON_CI:
        raise RuntimeError(f"the compiled {what} hksmooth_native.{name} is not built (setup.py); CI must build it")
    pytest.skip(f"the compiled {what} is not built (no C compiler at install)", allow_module_level=True)
