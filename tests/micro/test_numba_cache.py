"""numba's cache folder follows the DEM sources, so an edited kernel is never loaded stale."""

from pathlib import Path

import numba

import micro_worker.dem
from micro_worker.dem import source_salted_cache_dir


def test_the_cache_folder_changes_with_any_source_file(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "sub" / "b.py").write_text("y = 2\n")
    first = source_salted_cache_dir(tmp_path, base="/cache")
    assert first == source_salted_cache_dir(tmp_path, base="/cache")
    (tmp_path / "sub" / "b.py").write_text("y = 3\n")  # a file the kernel inlines
    second = source_salted_cache_dir(tmp_path, base="/cache")
    assert second != first and Path(second).parent == Path("/cache")
    other = tmp_path.parent / f"{tmp_path.name}_status.py"  # a file outside the folder
    other.write_text("OK = 0\n")
    third = source_salted_cache_dir(tmp_path, base="/cache", also=[other])
    other.write_text("OK = 1\n")
    assert third != second != source_salted_cache_dir(tmp_path, base="/cache", also=[other])


def test_the_dem_kernels_use_the_salted_folder():
    here = Path(micro_worker.dem.__file__).resolve().parent
    status = here.parent / "status.py"
    assert numba.config.CACHE_DIR == source_salted_cache_dir(here, also=[status])
    from micro_worker.dem.relax.loop import relax_loop

    locator = relax_loop._cache._cache_path  # the folder this kernel's cache lives in
    assert locator.startswith(numba.config.CACHE_DIR)
