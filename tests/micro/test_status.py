"""The outcome flags: one bit per cause, their values fixed (wire format, result files)."""

from micro_worker.status import RETRYABLE, STATUS_NAMES, Status, describe_status


def test_every_flag_is_one_distinct_bit_with_a_name():
    flags = [int(flag) for flag in Status if flag]
    assert all(f & (f - 1) == 0 for f in flags)  # powers of two
    assert len(set(flags)) == len(flags)
    assert set(STATUS_NAMES) == {flag for flag in Status if flag}


def test_the_integer_values_are_those_of_the_files_and_the_wire():
    assert (Status.MAX_ITER, Status.FIRE_STALLED, Status.CONTACT_NOT_CONVERGED) == (1, 16, 256)
    assert (Status.TANGENT_FAILED, Status.NONPOSITIVE_JACOBIAN) == (1 << 12, 1 << 20)
    assert Status.NO_PROGRESS == 512
    assert RETRYABLE == 1 | 8 | 16 | 512


def test_describe_status_names_set_flags_in_bit_order_and_unknown_bits():
    assert describe_status(0) == []
    assert describe_status(256 | 1) == ["max_iterations", "contact_not_converged"]
    assert describe_status((1 << 30) | 4) == ["overlap", "unknown_bits_0x40000000"]
