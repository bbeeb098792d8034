"""Shared fixtures; tests import the package from the repository checkout."""
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@pytest.fixture(scope="module", autouse=True)
def _domains_of_the_module():
    """The ROS domains a test module took are unlocked once its fixtures are torn down (its
    processes have stopped), so parallel test runs on this machine do not run out of them."""
    import ros_helpers
    mark = ros_helpers.domains_held()
    yield
    ros_helpers.release_domains(mark)
