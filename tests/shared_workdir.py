"""A working directory whose `../shared` is the shared test data, wherever FENCEKIT_SHARED puts it.

The example configs name their footage and models as `../shared/...`, relative to the working
directory, as a user runs them from the repository root. A test that runs an example from the
root would read the folder beside the checkout even when FENCEKIT_SHARED points elsewhere (and
fail, not skip, when that folder is absent); run from here, the example reads what
`shared_path` checked.
"""

from __future__ import annotations

from pathlib import Path

from conftest import SHARED


def workdir_beside_shared(tmp_path: Path) -> Path:
    """A fresh directory in `tmp_path` with `../shared` linked to the shared data."""
    (tmp_path / "shared").symlink_to(SHARED, target_is_directory=True)
    workdir = tmp_path / "work"
    workdir.mkdir()
    return workdir
