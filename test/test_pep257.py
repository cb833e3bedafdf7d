"""ROS 2's package docstring test (`ros2 pkg create --build-type ament_python` ships it):
ament_pep257 with ament's convention and the house style's exceptions (setup.cfg
[pydocstyle] add_ignore)."""
import configparser

import pytest

from conftest import ROOT
from test_flake8 import PATHS


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257(monkeypatch):
    from ament_pep257.main import main
    monkeypatch.chdir(ROOT)
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    ignored = cfg.get("pydocstyle", "add_ignore")
    rc = main(argv=[*PATHS, "--add-ignore", *ignored.split(",")])
    assert rc == 0, "Found code style errors / warnings"
