"""The parameter reference and the shipped params file are generated from the one parameter
table (sc3k_ros.node.params.PARAMETERS): both agree with it, and a hand edit is caught."""
import shutil

import yaml

from conftest import ROOT
from sc3k_ros.node.params import PARAMETERS
from sc3k_ros.tools import param_docs


def test_the_reference_and_the_params_file_agree_with_the_table():
    assert param_docs.main(["--root", str(ROOT), "--check"]) == 0


def test_every_parameter_is_in_both_with_its_default():
    doc = (ROOT / param_docs.DOC).read_text()
    values = yaml.safe_load((ROOT / param_docs.YAML).read_text())["/**"]["ros__parameters"]
    assert list(values) == list(PARAMETERS)
    for name, p in PARAMETERS.items():
        assert f"| `{name}` |" in doc and p.description in doc
        assert values[name] == p.default, name


def test_a_hand_edit_is_caught_and_regenerated(tmp_path):
    for rel in (param_docs.DOC, param_docs.YAML):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / rel, tmp_path / rel)
    yml = tmp_path / param_docs.YAML
    yml.write_text(yml.read_text().replace("num_points: 0", "num_points: 1024"))
    assert param_docs.main(["--root", str(tmp_path), "--check"]) == 1
    assert param_docs.main(["--root", str(tmp_path)]) == 0  # regenerated
    assert yml.read_text() == (ROOT / param_docs.YAML).read_text()
