"""The tests' mesh cache is a temporary directory, never under the user's home (see conftest.py)."""

from __future__ import annotations

import os
from pathlib import Path

from heartpatch import geometry as geo


def test_mesh_cache_is_not_under_the_home_directory(mesh_cache):
    home = Path.home().resolve()
    effective = geo.default_cache_dir().resolve()
    assert effective == mesh_cache.resolve()
    assert not effective.is_relative_to(home), f"the tests would write meshes under {home}: {effective}"
    # the programs and MPI children the tests start inherit the same cache
    assert Path(os.environ["HEARTPATCH_CACHE"]).expanduser().resolve() / "meshes" == effective
