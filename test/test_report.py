"""The figures in docs/RESULTS.md and docs/PERFORMANCE.md come from the committed result
files: every generated block equals what sc3k_core.evaluation.report renders from its file,
every block names a file that exists, and a block edited by hand (or a result file changed without
regenerating the documents) is caught."""
import shutil

import pytest

from conftest import ROOT
from sc3k_core.evaluation import report


DOCS = ROOT / "docs"


def test_the_documents_agree_with_their_result_files():
    assert report.main(["--docs", str(DOCS), "--check"]) == 0


def test_every_block_in_the_documents_has_its_result_file():
    names = {m.group("name") for doc in report.DOCS
             for m in report._BLOCK.finditer((DOCS / doc).read_text())}
    assert names, "no generated blocks in the documents"
    missing = [n for n in names if not (DOCS / report.BLOCKS[n][0]).is_file()]
    assert not missing, missing


def test_a_hand_edited_block_is_found_and_regenerated(tmp_path, capsys):
    docs = tmp_path / "docs"
    shutil.copytree(DOCS, docs)
    doc = docs / "RESULTS.md"
    text = doc.read_text()
    m = next(report._BLOCK.finditer(text))
    doc.write_text(text[:m.start("body")] + "| 99.9 | edited by hand |\n" + text[m.end("body"):])
    assert report.main(["--docs", str(docs), "--check"]) == 1
    assert m.group("name") in capsys.readouterr().err
    assert report.main(["--docs", str(docs)]) == 0  # regenerated
    assert doc.read_text() == text
    assert report.main(["--docs", str(docs), "--check"]) == 0


def test_an_unknown_block_name_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="unknown generated block"):
        report.update("<!-- generated: nonsense -->\nx\n<!-- /generated -->\n", tmp_path)
