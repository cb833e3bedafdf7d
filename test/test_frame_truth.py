"""The frames an unaligned run trains on against a generated recording's truth
(training/frame_truth.py): the bookkeeping of strict / modulo up / modulo every turn, and the
consensus over the real recording fixture (test/fixtures/recording, made by the generator
from the real KeypointNet bathtubs of test/fixtures/keypointnet) measured by the command."""
import subprocess
import sys

import numpy as np
import pytest

from conftest import FIXTURES, ROOT
from sc3k_core.geometry import axis_rotation
from sc3k_core.training.frame_truth import agreement
from sc3k_core.turns import TURNS

pytestmark = pytest.mark.timeout(600)
BAG = FIXTURES / "recording" / "bathtubs"


def test_agreement_counts_each_view_against_the_offset_most_views_share():
    """Twelve views whose frames are their truth times one shared offset, except three turned
    about the object's up (y), two about x and two at random: strictly 5 of 12 are right,
    modulo up 8, modulo every turn 10; by kind as well. A shared offset is found, not assumed
    to be the identity."""
    rng = np.random.default_rng(3)
    truth = axis_rotation(rng.uniform(-np.pi, np.pi, 12), 0) @ \
        axis_rotation(rng.uniform(-np.pi, np.pi, 12), 2)
    shared = axis_rotation(np.array([0.7]), 1)[0] @ axis_rotation(np.array([-1.1]), 0)[0]
    offsets = np.stack([shared] * 5 + [TURNS[2] @ shared] * 3 + [TURNS[1] @ shared] * 2
                       + list(axis_rotation(np.array([2.0, -2.5]), 2)))
    frames = truth @ offsets  # truth^T frames = the offset of each view
    kinds = np.array(["table", "any"] * 6)
    got = agreement(frames, truth, kinds)
    assert got["all"] == {"views": 12, "strict": pytest.approx(500 / 12),
                          "up": pytest.approx(800 / 12), "every": pytest.approx(1000 / 12)}
    # table views are the even ones: 0, 2, 4 with the offset, 6 turned about up, 8 about x
    assert got["table"]["strict"] == pytest.approx(50.0)
    assert got["table"]["up"] == pytest.approx(400 / 6)
    assert got["table"]["every"] == pytest.approx(500 / 6)
    # a frame off by a small angle still counts; one off by 15 degrees does not
    near = frames.copy()
    near[0] = truth[0] @ axis_rotation(np.array([np.radians(5.0)]), 2)[0] @ shared
    near[2] = truth[2] @ axis_rotation(np.array([np.radians(15.0)]), 0)[0] @ shared
    assert agreement(near, truth, kinds)["all"]["strict"] == pytest.approx(400 / 12)


def test_the_command_measures_a_fresh_consensus_of_the_fixture_bag():
    """python -m sc3k_core.training.frame_truth on the fixture bag: the consensus of its 48
    views, held-out none, against its truth.json, with the seen side and without; the table
    views come out right modulo every turn far more often than chance (a frame within 10
    degrees of one of four rotations is under 1 % of SO(3))."""
    code = ("import sys; from sc3k_core.training.frame_truth import main; "
            "sys.exit(main(sys.argv[1:]))")
    for extra in ([], ["--seen-side"]):
        proc = subprocess.run([sys.executable, "-c", code, "--bag", str(BAG), "--seeds", "0",
                               *extra], cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        out = proc.stdout.strip()
        assert out.startswith("seed 0, median fit "), out
        table = out.split("table (")[1]
        views, rest = table.split(")", 1)
        strict, up, every = (float(v) for v in rest.split("/"))
        assert int(views) > 0 and every >= 60.0, out


def test_a_bag_without_truth_or_a_folder_without_turns_is_a_clear_error(tmp_path):
    """A user's own recording has no truth.json, and a run without the cross-fit no
    crossfit_turns.npz, and a topic the bag does not carry is no recording of it: each is said
    in one line, with no traceback."""
    code = ("import sys; from sc3k_core.training.frame_truth import main; "
            "sys.exit(main(sys.argv[1:]))")
    cases = ((["--bag", str(tmp_path), "--seeds", "0"], "no truth.json"),
             (["--bag", str(BAG), "--run", str(tmp_path)], "crossfit_turns.npz: not found"),
             (["--bag", str(BAG), "--seeds", "0", "--held", "48"], "the bag has 48 views"),
             (["--bag", str(BAG), "--seeds", "0", "--topic", "/no/such"], "/no/such"))
    for args, said in cases:
        proc = subprocess.run([sys.executable, "-c", code, *args], cwd=ROOT,
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and said in proc.stderr, proc.stderr
        assert "Traceback" not in proc.stderr
