"""What a published pose promises: the declared turns (from the training clouds, by rule), the
pose's alternatives with their probabilities, and the calibrated gate of each promise; in the
core on real KeypointNet bathtubs, and over real DDS against the real node process."""
import numpy as np
import pytest

from conftest import declaring, with_up_sign

from sc3k_core.data.readers import prepare_clouds
from sc3k_core.geometry import random_rotations
from sc3k_core.inference.estimator import KeypointEstimator
from sc3k_core.inference.trust import Signals
from sc3k_core.symmetry import symmetry_masks
from sc3k_core.tracking.pipeline import FramePipeline, Job, PipelineConfig
from sc3k_core.turns import (declare, DeclaredSymmetry, group_indices, group_key, GROUP_KEYS,
                             parse_turns, reindexed, turn_index, TURNS, upright_turns)


def test_turns_form_the_klein_group_and_two_turns_imply_the_third():
    for i in range(4):
        for j in range(4):
            np.testing.assert_array_equal(TURNS[i] @ TURNS[j], TURNS[i ^ j])
        assert turn_index(TURNS[i]) == i
    assert group_indices(()) == (0,) and group_indices(["y"]) == (0, 2)
    assert group_indices(["x", "y"]) == (0, 1, 2, 3) and group_key("yx") == "xyz"
    assert {group_key(t) for t in ((), "x", "y", "z", "xz")} == set(GROUP_KEYS)
    assert parse_turns(["Y", "y", " z"]) == ("y", "z")
    with pytest.raises(ValueError, match="'q' is not a turn axis"):
        parse_turns(["q"])
    # an upright object can be turned about its up alone
    assert upright_turns(("x", "z"), 2) == ("z",) and upright_turns(("x",), 1) == ()
    assert upright_turns(["Y", "x"], 1) == ("y",)
    # two horizontal turns imply the one about up (x then z is y)
    assert upright_turns(("x", "z"), 1) == ("y",) and upright_turns(("x", "y"), 2) == ("z",)
    # probabilities of a pose's turns, seen from the pose turned about y: its own turn is y
    np.testing.assert_array_equal(reindexed([0.6, 0.1, 0.25, 0.05], 2), [0.25, 0.05, 0.6, 0.1])


def test_a_turn_is_declared_when_half_the_clouds_are_symmetric_under_it():
    masks = np.array([[True, True, False], [False, True, False], [False, True, True],
                      [False, False, True]])
    d = declare(masks, "four clouds")
    assert d.turns == ("y", "z") and d.shares == (0.25, 0.75, 0.5) and d.clouds == 4
    assert declare(masks, level=0.6).turns == ("y",)  # at least the level: z's half is not
    assert declare(masks[:3]).turns == ("y",)  # one cloud of three under z
    assert declare(np.zeros((0, 3), bool)).turns == ()
    again = DeclaredSymmetry.from_meta(d.to_meta())
    assert again.turns == d.turns and again.shares == d.shares and again.source == "four clouds"
    assert DeclaredSymmetry.from_meta(None) is None and DeclaredSymmetry.from_meta({}) is None


def test_the_bathtubs_declare_the_turn_about_up_and_nothing_else(bathtub_records):
    """The rule on the real fixture bathtubs (canonical clouds, the training input path):
    8 of the 9 test bathtubs are symmetric about their up axis (fixtures README), none under
    the turns that put them upside down."""
    clouds = prepare_clouds(bathtub_records, 2048, 0)
    d = declare(symmetry_masks(clouds, 0))
    assert d.turns == ("y",) and d.shares[1] >= 0.8 and d.shares[0] < 0.5 > d.shares[2]
    # a box-like shape declares every turn: an axis-aligned cuboid's surface
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (3000, 3)) * [1.0, 0.5, 0.3]
    face = rng.integers(0, 3, len(pts))
    pts[np.arange(len(pts)), face] = np.sign(rng.normal(size=len(pts))) * \
        np.array([1.0, 0.5, 0.3])[face]
    assert declare(symmetry_masks([pts.astype(np.float32)] * 3, 0)).turns == ("x", "y", "z")


@pytest.fixture(scope="module")
def est():
    return KeypointEstimator.from_checkpoint(device="cpu")


def test_the_bundled_model_declares_y_and_carries_every_groups_gate(est):
    assert est.symmetry is not None and est.symmetry.turns == ("y",)
    assert est.symmetry.clouds == 344 and est.symmetric_turns == ("y",)
    assert set(est.gate.calibrations) == set(GROUP_KEYS)
    promised = est.calibrated_threshold
    est.configure(symmetric_turns=())
    try:
        assert est.symmetric_turns == () and est.calibrated_threshold != promised
    finally:
        est.configure(symmetric_turns=None)


def test_the_gate_keeps_a_threshold_for_the_up_prior_and_older_gates_read_one(est):
    """The bundled gate's two thresholds survive its metadata; a gate written before the up
    prior had its own (no min_pose_confidence_up) reads its one threshold either way."""
    from sc3k_core.inference.trust import TrustGate
    meta = est.gate.to_meta()
    again = TrustGate.from_meta(meta)
    assert again.calibrations == est.gate.calibrations
    y = again.for_group("y")
    assert y.threshold_given(True) == y.threshold_up < y.threshold == y.threshold_given(False)
    for entry in meta["calibrations"].values():
        del entry["min_pose_confidence_up"]
    old = TrustGate.from_meta(meta).for_group("y")
    assert old.threshold_up is None and old.threshold_given(True) == y.threshold
    assert est.threshold_for(up_prior=True) == y.threshold_up
    assert est.threshold_for(up_prior=False) == est.calibrated_threshold == y.threshold


def test_each_threshold_is_chosen_on_the_views_it_gates(est, bathtub_records):
    """The real fixture views from any direction (no prior) and on a table with the up prior:
    the threshold without the prior is the lowest meeting the risk on the first alone, the
    one with it on the second alone; a fit on one kind only has that kind's."""
    from sc3k_core.evaluation.evaluate import parse_condition, prepare_objects
    from sc3k_core.evaluation.trust_fit import collect, fit_group, lowest_threshold, TrustSamples
    objects = prepare_objects(bathtub_records, 0)
    conditions = [parse_condition(n) for n in ("so3_partial_n0.005", "table_partial_n0.005_up")]
    samples = collect(est, objects, conditions, 2, 0)
    up = samples.up_prior
    assert up.tolist() == [False] * (2 * len(objects)) + [True] * (2 * len(objects))
    calibration, table = fit_group(samples, "y", 1.0)
    x, errors = samples.group("y")
    p = calibration.model.probability(x)

    def lowest(views):
        return lowest_threshold(errors[views], p[views], samples.condition[views], 1.0)
    assert calibration.threshold == lowest(~up) and calibration.threshold_up == lowest(up)
    assert calibration.threshold_up < calibration.threshold  # any direction needs more
    assert f"{calibration.threshold_up:g}" in table["table_partial_n0.005_up"]

    def part(views):
        return TrustSamples(Signals(*(a[views] for a in samples.signals)),
                            samples.turn_errors[views], samples.condition[views], up[views])
    only_up, _ = fit_group(part(up), "y", 1.0, model=calibration.model)
    assert only_up.threshold == only_up.threshold_up == calibration.threshold_up
    no_up, _ = fit_group(part(~up), "y", 1.0, model=calibration.model)
    assert no_up.threshold_up is None and no_up.threshold == calibration.threshold
    assert no_up.threshold_given(True) == calibration.threshold


def test_a_pose_and_its_alternative_are_the_estimate_and_its_turn(est, bathtub_records):
    """Each object's hypotheses: the pose first, then the pose turned 180 degrees about the
    object's own up axis; their probabilities are the scorer's for those frames, normalised
    over the two; a turn moves the rotation only (the object's origin stays)."""
    pipe = FramePipeline(est, None)
    clouds = [est.prepare((r.points @ R.T).astype(np.float32)) for r, R in
              zip(bathtub_records[:4], random_rotations(4, "so3", np.random.default_rng(3)))]
    result = pipe.process(Job(None, "cam", clouds, [3, 5, 7, 9], 0.0, 0.0),
                          PipelineConfig(report_symmetries=False))
    assert result.turns == ("y",)
    for o in result.objects:
        pose, alt = o.hypotheses
        assert (pose.turn, alt.turn) == (0, 2)
        np.testing.assert_allclose(pose.R, o.estimate.pose.R)
        np.testing.assert_allclose(alt.R, o.estimate.pose.R @ TURNS[2], atol=1e-9)
        np.testing.assert_allclose(alt.t, pose.t)
        p = o.estimate.turn_probs
        assert pose.probability + alt.probability == pytest.approx(1.0)
        assert pose.probability == pytest.approx(p[0] / (p[0] + p[2]))
        np.testing.assert_allclose(alt.axis, o.estimate.pose.R[:, 1], atol=1e-9)
        # the calibrated confidence reads the promise's calibration (modulo the turn about y)
        promised = est.gate.for_group("y").model.of(Signals.of([o.estimate]), "y")[0]
        assert o.estimate.pose_confidence == pytest.approx(float(promised))
    est.configure(symmetric_turns=())
    try:
        strict = pipe.process(Job(None, "cam", clouds, [3, 5, 7, 9], 0.0, 0.0),
                              PipelineConfig(report_symmetries=False))
        assert strict.turns == () and all(len(o.hypotheses) == 1 for o in strict.objects)
        assert all(o.hypotheses[0].probability == 1.0 for o in strict.objects)
    finally:
        est.configure(symmetric_turns=None)


def test_the_default_gate_publishes_most_views_and_keeps_the_promise(est, bathtub_records):
    """The bundled model's default gate on the 9 real test bathtubs, whole and turned at
    random, clean: most poses published, none of them off the promise (within 10 degrees of
    the truth modulo the object's own symmetry and the turn about up). Measured: 36 of 36."""
    from sc3k_core.evaluation.evaluate import (condition_views, parse_condition, prepare_objects,
                                               promise_errors, view_estimates, view_turn_errors)
    objects = prepare_objects(bathtub_records)
    views, R = condition_views(objects, parse_condition("so3_whole"), 4, 0)
    answers = view_estimates(est, views, axes=False)
    errors = promise_errors(view_turn_errors(answers, R.reshape(len(objects), 4, 3, 3),
                                             objects), est.symmetric_turns)
    published = answers.pose_confidence >= est.calibrated_threshold
    assert published.mean() >= 0.75, answers.pose_confidence
    assert (errors[published] <= 10.0).all(), errors[published]


def test_with_the_up_prior_only_the_declared_turn_about_up_is_an_alternative(
        bundled_model_path, bathtub_records, tmp_path):
    """A model declaring the turns about x and y (its up): on real table views given their
    true up, every candidate frame stands +y along gravity, so the scorer gives the turns
    about the horizontal axes no probability, and the promise, the hypotheses and the gate
    are the ones modulo the turn about y alone; without the prior all are modulo x and y
    (the group x, y, z). An override is taken as given; a model with no known up keeps its
    declaration."""
    from sc3k_core.evaluation.evaluate import condition_views, parse_condition, prepare_objects
    from sc3k_core.inference.settings import EstimatorSettings
    path = declaring(bundled_model_path, tmp_path / "xy.safetensors", ("x", "y"),
                     {"y": 0.77, "xyz": 0.66})
    est = KeypointEstimator.from_checkpoint(path, device="cpu")
    gate = est.gate
    assert est.turns_for() == ("x", "y") and est.turns_for(up_prior=True) == ("y",)
    up = EstimatorSettings(up=(0.0, 0.0, 1.0))
    assert est.turns_for(up) == ("y",) and est.turns_for(up, up_prior=False) == ("x", "y")
    assert est.calibration_for(up) == gate.for_group("y") != gate.for_group("xyz")
    assert est.threshold_for(up) == gate.for_group("y").threshold_up == 0.77
    assert est.threshold_for(up_prior=False) == gate.for_group("xyz").threshold
    assert est.turns_for(up.replace(symmetric_turns=("x",))) == ("x",)

    objects = prepare_objects(bathtub_records[:4])
    views, R = condition_views(objects, parse_condition("table_partial_n0.005_up"), 2, 0)
    clouds = [est.prepare(v) for v in views]
    with_up = est.estimate_many(clouds, up=R[:, :, 1])
    probs = np.array([e.turn_probs for e in with_up])
    assert probs[:, [1, 3]].max() < 1e-6 and (probs[:, 2] > 0).any(), probs
    np.testing.assert_allclose(
        [e.pose_confidence for e in with_up],
        gate.for_group("y").model.of(Signals.of(with_up), "y"))
    assert all(e.upright for e in with_up)
    # a turned copy of an estimate made with the prior keeps its promise (the settings
    # hold no up here): its confidence reads the calibration modulo y as well
    turned = est.poses.turned(with_up[0], TURNS[2])
    assert turned.upright and turned.pose_confidence == pytest.approx(float(
        gate.for_group("y").model.of(Signals.of([turned]), "y")[0]))
    free = est.estimate_many(clouds)
    assert not any(e.upright for e in free)
    np.testing.assert_allclose(
        [e.pose_confidence for e in free],
        gate.for_group("xyz").model.of(Signals.of(free), ("x", "y")))

    pipe = FramePipeline(est, None)
    job = Job(None, "cam", clouds[:1], None, 0.0, 0.0)
    est.set_settings(EstimatorSettings(up=tuple(R[0, :, 1])))
    result = pipe.process(job, PipelineConfig(report_symmetries=False))
    assert result.turns == ("y",)
    assert [h.turn for h in result.objects[0].hypotheses] == [0, 2]
    est.set_settings(EstimatorSettings())
    result = pipe.process(job, PipelineConfig(report_symmetries=False))
    assert [h.turn for h in result.objects[0].hypotheses] == [0, 1, 2, 3]

    unknown = KeypointEstimator.from_checkpoint(
        with_up_sign(path, tmp_path / "xy_unknown.safetensors", 0), device="cpu")
    assert unknown.turns_for(up) == ("x", "y") == unknown.turns_for(up_prior=True)


def test_the_gate_fitted_for_a_declaration_reports_the_up_priors_group(
        bundled_model_path, bathtub_records):
    """fit_gate on a model declaring x and y, on the real fixture views from any direction
    and on a table with the up prior: the threshold it reports with the prior, and the rows
    of the condition with the prior, are those of the group y (what the node reads with
    up_axis), the rest those of the declared group (x, y, z)."""
    from sc3k_core.evaluation.calibrate import fit_gate
    from sc3k_core.evaluation.evaluate import parse_condition
    est = KeypointEstimator.from_checkpoint(bundled_model_path, device="cpu")
    conditions = [parse_condition(n) for n in ("so3_partial_n0.005", "table_partial_n0.005_up")]
    fitted = fit_gate(est, bathtub_records, DeclaredSymmetry(("x", "y"), (0.6, 0.9, 0.1), 9),
                      n_views=2, conditions=conditions)
    gate = fitted.trust.gate
    head = fitted.lines[1]
    assert head.startswith(f"trust gate: min_pose_confidence {gate.for_group('xyz').threshold:g}, "
                           f"{gate.for_group('y').threshold_up:g} with a gravity prior (up_axis) "
                           "modulo y "), head
    rows = {line.split(":")[0].strip(): line for line in fitted.lines[2:]}
    assert set(rows) == {"so3_partial_n0.005", "table_partial_n0.005_up modulo y"}

    def cells(table):
        return "; ".join(f"threshold {t}: published {r['coverage']:.1f} %, risk "
                         f"{r['risk']:.2f} %" for t, r in table.items())
    tables = fitted.trust.tables
    assert rows["table_partial_n0.005_up modulo y"].endswith(
        ": " + cells(tables["y"]["table_partial_n0.005_up"]))
    assert rows["so3_partial_n0.005"].endswith(": " + cells(tables["xyz"]["so3_partial_n0.005"]))
    # the two groups differ on these views, so the checks above tell which one was read
    assert tables["y"]["table_partial_n0.005_up"] != tables["xyz"]["table_partial_n0.005_up"] \
        or gate.for_group("y").threshold_up != gate.for_group("xyz").threshold_up
