"""Path files with a header line (micro_worker.dem.loading.read_path_table,
micro_worker.dem.mixed.load_mixed_path / load_path): F or the stress per pair 11, 12, 22, and
files without a header keeping their meaning (four F columns)."""

import numpy as np
import pytest

from micro_worker.dem.loading import PathFormatError, load_path_file
from micro_worker.dem.mixed import MixedControl, load_mixed_path, load_path


def write(tmp_path, text, name="path.txt"):
    f = tmp_path / name
    f.write_text(text)
    return f


@pytest.mark.parametrize(
    "header",
    ["# F11 F12 sigma22", "F11 F12 sigma22", "#F11, F12, sigma22", "F11,F12,sigma22  # units"],
)
def test_mixed_header_with_or_without_hash(tmp_path, header):
    f = write(tmp_path, f"# a comment line\n\n{header}\n1 0.001 -100\n1.0, 0.002, -110 # row 2\n")
    c = load_mixed_path(f)
    assert c.modes == ("F", "F", "sigma") and c.measure == "cauchy"
    np.testing.assert_array_equal(c.targets, [[1, 0.001, -100], [1, 0.002, -110]])
    assert isinstance(load_path(f), MixedControl)


def test_columns_in_any_order_and_piola(tmp_path):
    c = load_mixed_path(write(tmp_path, "P22 F12 P11\n-100 0.01 -90\n"))
    assert c.modes == ("sigma", "F", "sigma") and c.measure == "piola"
    np.testing.assert_array_equal(c.targets, [[-90, 0.01, -100]])


def test_files_without_a_header_are_four_f_columns(tmp_path):
    text = "# my experiment\n1.001 0 0 0.999\n1.002, 0.001, 0, 0.998\n"
    F = load_path_file(write(tmp_path, text))
    assert F.shape == (3, 2, 2)  # identity prepended
    np.testing.assert_array_equal(F[2], [[1.002, 0.001], [0, 0.998]])
    np.testing.assert_array_equal(load_path(write(tmp_path, text, "b.txt")), F)
    # the F header of the old files' first line, and the F columns reordered or without F21
    same = load_path_file(write(tmp_path, "# F11 F12 F21 F22\n" + text, "c.txt"))
    np.testing.assert_array_equal(same, F)
    F2 = load_path_file(write(tmp_path, "F22 F11 F12\n0.999 1.001 0\n", "d.txt"))
    np.testing.assert_array_equal(F2[1], [[1.001, 0], [0, 0.999]])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("F11 F12 sigma33\n1 0 -1\n", "line 1, column 3: unknown column name 'sigma33'; admis"),
        ("# F11 F12 sgma22\n1 0 -1\n", "unknown column name 'sgma22'"),
        ("F11 F12 sigma22 F22\n1 0 -1 1\n", "line 1, column 4: component 22 named twice"),
        ("F11 sigma22\n1 -1\n", "line 1: no column for the pair 12"),
        ("F11 F12 F21 sigma22\n1 0 0 -1\n", "line 1, column 3 (F21): under mixed control F21 = 0"),
        ("sigma11 F12 P22\n-1 0 -1\n", "sigma and P columns in one file"),
        ("F11 F12 sigma22\n\n1 0 -1\n1 x -1\n", "line 4, column 2 (F12): 'x' is not a number"),
        ("F11 F12 sigma22\n0 0 -1\n", "line 2, column 1 (F11): F11 must be > 0"),
        ("sigma11 F12 F22\n-1 0 1\n-1 0 -0.5\n", "line 3, column 3 (F22): F22 must be > 0"),
        ("F11 F12 sigma22\n1 0\n", "line 2: expected 3 values F11 F12 sigma22"),
        ("F11 F12 sigma22\n1 0 nan\n", "line 2, column 3 (sigma22): 'nan' is not finite"),
        ("# F11 F12 sigma22\n", "no rows of values"),
        ("", "no rows of values"),
    ],
)
def test_bad_mixed_files(tmp_path, text, message):
    f = write(tmp_path, text)
    with pytest.raises(PathFormatError, match="path.txt") as err:
        load_path(f)
    assert message in str(err.value)


def test_each_reader_refuses_the_other_kind(tmp_path):
    with pytest.raises(PathFormatError, match="no header line naming the columns"):
        load_mixed_path(write(tmp_path, "1 0 0 1\n"))
    with pytest.raises(PathFormatError, match="line 1: the header names stress columns"):
        load_path_file(write(tmp_path, "F11 F12 sigma22\n1 0 -1\n", "b.txt"))
    with pytest.raises(PathFormatError, match=r"line 2: expected 4 values F11 F12 F21 F22"):
        load_path_file(write(tmp_path, "\n1 0 0\n", "c.txt"))
    with pytest.raises(PathFormatError, match=r"line 1, column 4 \(F22\): 'abc' is not a num"):
        load_path_file(write(tmp_path, "1 0 0 abc\n", "d.txt"))


def test_a_comment_that_only_looks_like_a_header_is_skipped(tmp_path):
    """A comment is a header only when one of its tokens is a column name: `# run01 case02`
    stays a comment (and `# F11 F12 sgma22` is a header with a typo, test_bad_mixed_files)."""
    path = tmp_path / "f.txt"
    path.write_text("# run01 case02\n1 0.001 0 1\n")
    F = load_path(path)
    assert isinstance(F, np.ndarray) and F.shape == (2, 2, 2)
    assert F[1, 0, 1] == 0.001
