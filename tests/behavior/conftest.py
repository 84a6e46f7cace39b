import shutil

import pytest


@pytest.fixture
def data(task, tmp_path):
    """A copy of the shared ``task`` fixture (episodes 10, 20, 30) that a test may write into."""
    dst = tmp_path / "data"
    shutil.copytree(task, dst)
    return str(dst)
