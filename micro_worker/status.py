"""Every outcome flag of an RVE relaxation, its tangent and a material evaluation: one IntFlag.

A status is an integer bit set (0 = converged); each bit names one cause, so the codes of the
relaxation, of the batch's tangent and of the macro material never collide. The integer
values are part of the wire format and of result files: they do not change.
"""

from __future__ import annotations

from enum import IntFlag


class Status(IntFlag):
    """Outcome flags; ``Status(code).names()`` lists the set ones."""

    OK = 0
    MAX_ITER = 1  # iteration budget spent before convergence
    NOT_FINITE = 2  # NaN or inf in forces or positions
    OVERLAP = 4  # overlap beyond overlap_limit · min radius
    UNSTABLE = 8  # residual grew by diverge_factor: time step beyond stability
    FIRE_STALLED = 16  # more than n_negative_max FIRE steps with P <= 0
    CELL_TOO_SMALL = 32  # cut-off >= half the cell width: minimum image ambiguous
    HISTORY_LOST = 64  # a touching pair fell out of the pair list (internal error)
    PENALTY_UNSTABLE = 128  # a boundary penalty alone is unstable at the time step
    CONTACT_NOT_CONVERGED = 256  # an ellipse pair's common normal failed 20 iterations running
    NO_PROGRESS = 512  # the residual did not halve within stall_window iterations (a cycle)
    TANGENT_FAILED = 1 << 12  # the stress converged but a tangent relaxation did not
    NONPOSITIVE_JACOBIAN = 1 << 20  # det F <= 0 or F not finite: the point was not evaluated
    STRETCH_LIMIT = 1 << 21  # a principal stretch beyond limits.MAX_STRETCH: not evaluated

    def names(self) -> list[str]:
        """Names of the set flags, lowest bit first (empty: converged)."""
        return [STATUS_NAMES[flag] for flag in Status if flag and self & flag]


STATUS_NAMES = {
    Status.MAX_ITER: "max_iterations",
    Status.NOT_FINITE: "not_finite",
    Status.OVERLAP: "overlap",
    Status.UNSTABLE: "unstable",
    Status.FIRE_STALLED: "fire_stalled",
    Status.CELL_TOO_SMALL: "cell_too_small",
    Status.HISTORY_LOST: "history_lost",
    Status.PENALTY_UNSTABLE: "penalty_unstable",
    Status.CONTACT_NOT_CONVERGED: "contact_not_converged",
    Status.NO_PROGRESS: "no_progress",
    Status.TANGENT_FAILED: "tangent_failed",
    Status.NONPOSITIVE_JACOBIAN: "nonpositive_jacobian",
    Status.STRETCH_LIMIT: "stretch_limit",
}
"""The names written to logs and result files."""

RETRYABLE = Status.MAX_ITER | Status.FIRE_STALLED | Status.UNSTABLE | Status.NO_PROGRESS
"""Failures of the solver rather than of the model: another method may converge."""

# a plain int: ~ of an IntFlag keeps only the defined bits, and unknown ones must show
_KNOWN = sum(int(flag) for flag in Status)


def describe_status(status: int) -> list[str]:
    """Names of the flags set in ``status`` (empty list: converged); unknown bits are named."""
    names = Status(int(status) & _KNOWN).names()
    unknown = int(status) & ~_KNOWN
    if unknown:
        names.append(f"unknown_bits_{unknown:#x}")
    return names
