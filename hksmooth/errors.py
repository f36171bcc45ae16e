"""Exception types raised by hksmooth.

Every problem with user input is a :class:`HKSmoothError`, a subclass of
``ValueError``, so ``except ValueError`` keeps working for callers that do not
care about the distinction.
"""

from __future__ import annotations

__all__ = [
    "HKSmoothError",
    "DomainError",
    "InputDataError",
    "MaskError",
    "MemoryBudgetError",
    "ConvergenceError",
    "TruncationError",
]


class HKSmoothError(ValueError):
    """Base class for problems with the input given to hksmooth."""


class DomainError(HKSmoothError):
    """The domain (mask, mesh or graph) cannot be used as given."""


class InputDataError(HKSmoothError):
    """Values, images or parameters are invalid for the requested operation."""


class MaskError(InputDataError):
    """The mask given for an image cannot be its domain (not binary, empty, another grid).

    ``str(error)`` is the library's message.  Its parts are kept so that a
    command line can name the mask file and its own option instead of the
    keyword argument:

    Attributes
    ----------
    problem : str
        What is wrong, e.g. ``'is empty: no voxel is inside the domain'``.
    remedy : str
        How to fix it, in words.
    parameter : str or None
        The keyword argument the remedy refers to (``'mask_threshold'``), or
        None.
    """

    def __init__(self, problem: str, remedy: str = "", *, parameter: str | None = None):
        self.problem = problem
        self.remedy = remedy
        self.parameter = parameter
        text = f"mask {problem}"
        if remedy:
            text += f"; {remedy}" + (f" ({parameter}=...)" if parameter else "")
        super().__init__(text)

    def __reduce__(self):  # keep the parts when pickled (e.g. sent back by a worker process)
        return (_rebuild_mask_error, (type(self), self.problem, self.remedy, self.parameter))


def _rebuild_mask_error(cls, problem, remedy, parameter):
    return cls(problem, remedy, parameter=parameter)


class TruncationError(InputDataError):
    """A truncated eigenbasis would smooth with an error bound above ``tol``.

    Raised where the mode count was given (``n_eigs``, ``--n-eigs``) and the
    bound ``exp(-sigma lambda_k)`` exceeds the tolerance; accepted by name
    with ``allow_truncation=True`` (``--allow-truncation``).

    Attributes
    ----------
    bound : float
        The relative error bound the result would have.
    tol : float
        The tolerance asked for.
    """

    def __init__(self, message: str, *, bound: float = float("nan"), tol: float = float("nan")):
        super().__init__(message)
        self.bound = bound
        self.tol = tol

    def __reduce__(self):  # keep the numbers when pickled (e.g. sent back by a worker process)
        return (_rebuild_truncation_error, (type(self), str(self), self.bound, self.tol))


def _rebuild_truncation_error(cls, message, bound, tol):
    return cls(message, bound=bound, tol=tol)


class MemoryBudgetError(HKSmoothError):
    """The requested eigenbasis would not fit in the memory budget."""


class ConvergenceError(RuntimeError):
    """An iterative solver did not reach the requested accuracy."""
