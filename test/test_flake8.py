"""ROS 2's package lint test (`ros2 pkg create --build-type ament_python` ships it):
ament_flake8 over the package's code with its configuration (setup.cfg [flake8])."""
import pytest

from conftest import ROOT

PATHS = ("sc3k_core", "sc3k_ros", "msg_tools", "test", "setup.py")


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8(monkeypatch):
    from ament_flake8.main import main_with_errors
    monkeypatch.chdir(ROOT)
    rc, errors = main_with_errors(argv=["--config", str(ROOT / "setup.cfg"), *PATHS])
    assert rc == 0, f"Found {len(errors)} code style errors / warnings:\n" + "\n".join(errors)
