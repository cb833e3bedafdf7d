"""The canonicaliser interface and its three implementations on real KeypointNet fixture clouds:
rotation equivariance, the choice among the 24 candidate frames, the unsupervised template fit,
the ICP refinement, and the checkpoint layout the interface must keep."""
import numpy as np
import pytest
import torch

from sc3k_core.checkpoint import load_checkpoint
from sc3k_core.config import CANONICALIZERS, Config
from sc3k_core.geometry import axis_angle_to_matrix, geodesic_angle, random_rotations
from sc3k_core.inference.canonical import (_chamfer, aligned_template, candidate_clouds,
                                           candidate_frames, canonical_rotation,
                                           CanonicalizerError, fit_template, icp_refine,
                                           LearnedCanonicalizer, nearest_candidate,
                                           NoCanonicalizer, rescored_logits, template_choice,
                                           TemplateCanonicalizer)
from sc3k_core.inference.model import build_canonicalizer, CANONICALIZER_TYPES, KeypointModel
from sc3k_core.inference.model_io import load_model
from sc3k_core.preprocess import model_input, prepare_cloud


def _clouds(records, n: int, seed: int = 0) -> np.ndarray:
    """(R, n, 3) canonical-pose fixture clouds, centred in their unit sphere."""
    rng = np.random.default_rng(seed)
    return np.stack([model_input(prepare_cloud(r.points), n, "fps", rng).points for r in records])


def _rotations(n: int, seed: int) -> torch.Tensor:
    return torch.from_numpy(random_rotations(n, "so3", np.random.default_rng(seed))).float()


def _degrees(R1: torch.Tensor, R2: torch.Tensor) -> np.ndarray:
    return torch.rad2deg(geodesic_angle(R1, R2)).numpy()


@pytest.fixture(scope="module")
def clouds(bathtub_records):
    return _clouds(bathtub_records, 2048)


@pytest.fixture(scope="module")
def models(clouds, pca_learned_model_path):
    """Canonicaliser name -> a KeypointModel using it: a trained pca_learned checkpoint
    (test/fixtures/models), a
    seeded network with a template fitted on the fixture clouds for pca_template."""
    out = {"pca_learned": load_model(pca_learned_model_path).model}
    for name in ("pca_template", "none"):
        cfg = Config()
        cfg.model.canonicalizer = name
        torch.manual_seed(0)
        model = KeypointModel(cfg.model).eval()
        model.canonicalizer.fit(clouds, cfg)
        out[name] = model
    return out


def test_one_implementation_per_configured_name():
    assert set(CANONICALIZER_TYPES) == set(CANONICALIZERS)
    for name in CANONICALIZERS:
        cfg = Config().model
        cfg.canonicalizer = name
        assert build_canonicalizer(cfg).name == name
    cfg.canonicalizer = "pca_magic"
    with pytest.raises(ValueError, match="unknown canonicalizer 'pca_magic'"):
        build_canonicalizer(cfg)


def test_none_leaves_the_cloud_in_its_own_frame(clouds, models):
    x = torch.from_numpy(clouds[:2])
    frame = NoCanonicalizer(Config().model)(x)
    assert torch.equal(frame.rotation, torch.eye(3).expand(2, 3, 3))
    assert frame.logits is None and frame.candidates is None
    with torch.no_grad():
        out = models["none"](x @ _rotations(2, 0).transpose(1, 2))
    # the network sees the rotated cloud as it is: no canonical frame, no frame scores
    assert out.frame_logits is None
    torch.testing.assert_close(out.net_points.norm(dim=2).amax(1), torch.ones(2))


@pytest.mark.parametrize("name", ["pca_template", "pca_learned"])
def test_frame_and_keypoints_rotate_with_the_input(name, clouds, models):
    model = models[name]
    x = torch.from_numpy(clouds)
    R = _rotations(len(x), 3)
    xr = x @ R.transpose(1, 2)
    with torch.no_grad():
        f, fr = model.canonicalizer(x), model.canonicalizer(xr)
        kp, kpr = model(x).keypoints, model(xr).keypoints
    # x R^T (R Q) = x Q: the rotated cloud lands where the original did
    torch.testing.assert_close(fr.rotation, R @ f.rotation, atol=1e-5, rtol=0)
    torch.testing.assert_close(xr @ fr.rotation, x @ f.rotation, atol=1e-5, rtol=0)
    torch.testing.assert_close(kpr, kp @ R.transpose(1, 2), atol=1e-5, rtol=0)
    assert f.candidates.shape == (len(x), 24, 3, 3)


def test_template_choice_picks_the_candidate_nearest_the_true_rotation(bathtub_records):
    # Each cloud against a template of its own shape in the canonical frame: the candidate the
    # Chamfer score picks is the one closest to the rotation that was applied. Dense template
    # and score samples: bathtubs are near-symmetric, the true candidate and the one turned by
    # 180 degrees differ little in Chamfer, and 256-point samples' noise can swap them.
    full, sub = _clouds(bathtub_records, 2048, 0), _clouds(bathtub_records, 1024, 1)
    for seed in range(3):
        R = _rotations(len(sub), seed)
        xr = torch.from_numpy(sub) @ R.transpose(1, 2)
        cands = candidate_frames(xr)
        for i in range(len(sub)):
            template = torch.from_numpy(aligned_template(full[i:i + 1], 1024, seed))
            choice = template_choice(xr[i:i + 1], cands[i:i + 1], template, score_points=256)
            assert choice == nearest_candidate(cands[i:i + 1], R[i:i + 1])
            # principal axes are near the canonical ones: the nearest candidate is close
            assert _degrees(cands[i, choice], R[i:i + 1]) < 10


def test_nearest_candidate_is_the_one_at_the_smallest_angle(clouds):
    x = torch.from_numpy(clouds[:3])
    cands = candidate_frames(x)
    R = _rotations(3, 5)
    angles = geodesic_angle(cands, R[:, None].expand_as(cands))
    assert torch.equal(nearest_candidate(cands, R), angles.argmin(1))


def test_learned_choice_teacher_forcing_and_the_trained_head(clouds, models):
    canon = models["pca_learned"].canonicalizer
    assert isinstance(canon, LearnedCanonicalizer)
    x = torch.from_numpy(clouds)
    R = _rotations(len(x), 3)
    xr = x @ R.transpose(1, 2)
    with torch.no_grad():
        forced = canon(xr, R, teacher_forcing=True)
        free = canon(xr, R)
    assert torch.equal(forced.target, nearest_candidate(forced.candidates, R))
    # forced: the true candidate, refined by ICP, within a few degrees of the true frame
    assert (_degrees(forced.rotation, R) < 10).all()
    # free: the head's own choice; right well above chance (1 in 24) on these test clouds
    assert torch.equal(free.logits, forced.logits)
    assert int((free.logits.argmax(1) == free.target).sum()) >= 3


def test_rescoring_rerates_the_best_candidates_over_every_point(clouds, models):
    """rescored_logits: the top candidates get the mean score of the N // n interleaved
    n-point subsets (every point once), the others keep their first scores; no re-rating when
    the cloud has no more than n points; the choice stays rotation-equivariant; training never
    re-rates."""
    import copy
    canon = models["pca_learned"].canonicalizer
    n = 2 * canon.cfg.score_points
    x = torch.from_numpy(clouds)
    R = _rotations(len(x), 7)
    xr = x @ R.transpose(1, 2)
    cands = candidate_frames(xr)
    head = canon.frame_head
    S = xr.shape[1] // n
    assert S == 8  # 2048 points, 256 per subset
    with torch.no_grad():
        first = head(candidate_clouds(xr, cands, n))
        # every candidate's mean over the subsets, computed subset by subset
        mean = torch.stack([head(candidate_clouds(xr[:, s::S], cands, n)) for s in range(S)]
                           ).mean(0)
        torch.testing.assert_close(rescored_logits(head, xr, cands, first, 24, n), mean)
        top = rescored_logits(head, xr, cands, first, 4, n)
        best = torch.zeros_like(first, dtype=torch.bool).scatter(1, first.topk(4, 1).indices, True)
        assert torch.equal(top[~best], first[~best])
        torch.testing.assert_close(top[best], mean[best])
        assert not torch.equal(top, first)
        assert torch.equal(rescored_logits(head, xr[:, :n], cands, first, 4, n), first)
        assert torch.equal(rescored_logits(head, xr, cands, first, 0, n), first)
        f, fr = canon(x, rescore=4), canon(xr, rescore=4)
    torch.testing.assert_close(fr.rotation, R @ f.rotation, atol=1e-5, rtol=0)
    torch.testing.assert_close(fr.logits, top)
    training = copy.deepcopy(canon).train()  # a copy: a training forward moves BN statistics
    assert torch.equal(training.choose(xr, cands, None, False, rescore=4)[1],
                       training.frame_head(candidate_clouds(xr, cands, n)))


def test_fit_template_aligns_randomly_rotated_clouds(bathtub_records):
    canonical = torch.from_numpy(_clouds(bathtub_records, 1024))
    R = _rotations(len(canonical), 7)
    rotated = canonical @ R.transpose(1, 2)
    template = torch.from_numpy(fit_template(list(rotated.numpy()), 256, score_points=128))
    assert template.shape == (256, 3) and torch.isfinite(template).all()
    aligned = rotated @ canonical_rotation(rotated, template)

    def mean_pairwise_chamfer(c: torch.Tensor) -> float:
        d = torch.stack([_chamfer(c, c[i:i + 1]) for i in range(len(c))])  # (n, n), 0 diagonal
        return float(d.sum() / (len(c) * (len(c) - 1)))
    # as close to each other as the dataset's own alignment makes them, far from the rotated
    ours, truth = mean_pairwise_chamfer(aligned), mean_pairwise_chamfer(canonical)
    assert ours < 1.1 * truth + 1e-3
    assert ours < 0.3 * mean_pairwise_chamfer(rotated)


def test_icp_refine_undoes_a_small_rotation(bathtub_records):
    full, sub = _clouds(bathtub_records, 2048, 0), _clouds(bathtub_records, 1024, 1)
    rng = np.random.default_rng(2)
    axis = rng.normal(size=(len(sub), 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    S = torch.from_numpy(axis_angle_to_matrix(axis * np.deg2rad(5.0))).float()
    for i in range(len(sub)):
        moved = torch.from_numpy(sub[i:i + 1]) @ S[i:i + 1].transpose(1, 2)  # 5 degrees off
        template = torch.from_numpy(full[i])
        Q = icp_refine(moved, torch.eye(3)[None], template, points=256, iters=5)
        assert _degrees(Q, S[i:i + 1]) < 1.0
        Q3 = icp_refine(moved, torch.eye(3)[None], template, points=256, iters=3)
        assert _degrees(Q3, S[i:i + 1]) < 5.0  # the default iterations already halve it mostly


def test_fit_sets_the_template_and_refuses_what_it_cannot_learn(clouds):
    cfg = Config()
    learned = LearnedCanonicalizer(cfg.model)
    learned.fit(clouds, cfg)
    # pca_learned on aligned data: the template is drawn from the clouds' union
    union = torch.from_numpy(clouds.reshape(-1, 3))
    assert (learned.template[:, None] == union[None]).all(2).any(1).all()
    cfg.data.aligned = "false"
    with pytest.raises(CanonicalizerError, match="the trainer's consensus frame first"):
        learned.fit(clouds, cfg)
    learned.fit(clouds, cfg, shared_pose=True)  # what the trainer says of pseudo-aligned clouds
    template = TemplateCanonicalizer(cfg.model)
    template.fit(clouds, cfg)  # needs no alignment
    assert float(template.template.norm(dim=1).max()) > 0.5


@pytest.mark.parametrize("name", CANONICALIZERS)
def test_checkpoint_layout_is_the_bundled_models(name, bundled_model_path):
    cfg = Config().model
    cfg.canonicalizer = name
    model = KeypointModel(cfg)
    keys = set(model.state_dict())
    assert "template" in keys and not [k for k in keys if k.startswith("canonicalizer.")]
    learned = name in ("pca_learned", "grid_learned")
    assert any(k.startswith("frame_head.") for k in keys) == learned
    tensors, meta = load_checkpoint(bundled_model_path)
    if name == meta["config"]["model"]["canonicalizer"]:  # the shipped checkpoint's names
        assert {f"model/{k}" for k in keys} == set(tensors) - {"reference_keypoints"}
    # and a state dict in that layout loads back into the canonicaliser's own tensors
    state = {k: torch.full_like(v, 0.5) if v.is_floating_point() else v
             for k, v in model.state_dict().items()}
    other = KeypointModel(cfg)
    other.load_state_dict(state)
    assert torch.equal(other.canonicalizer.template, torch.full((cfg.template_points, 3), 0.5))


def test_upright_frames_put_the_canonical_up_on_gravity_and_rotate_with_the_cloud(
        bathtub_records):
    from sc3k_core.inference.canonical import keep_upright, upright_frames
    rng = np.random.default_rng(5)
    pts = bathtub_records[1].points.astype(np.float32)
    x = torch.from_numpy(pts - pts.mean(0))[None]
    up = torch.tensor([[0.3, 0.9, -0.2]])
    up = up / up.norm()
    F = upright_frames(x, up, up_axis=1)  # (1, 24, 3, 3)
    assert F.shape == (1, 24, 3, 3)
    assert torch.allclose(F[0, :, :, 1], up.expand(24, 3), atol=1e-5)  # column 1 is up
    assert torch.allclose(torch.linalg.det(F[0]), torch.ones(24), atol=1e-5)
    assert torch.allclose(F[0].transpose(1, 2) @ F[0], torch.eye(3).expand(24, 3, 3), atol=1e-5)
    yaws = torch.rad2deg(torch.atan2(F[0, :, 2, 0], F[0, :, 0, 0]))  # 24 distinct yaws
    assert len(torch.unique(torch.round(yaws))) == 24
    # rotating the cloud and the up together rotates the set of frames with them
    R = torch.from_numpy(random_rotations(1, "so3", rng)).float()
    G = upright_frames(x @ R.transpose(1, 2), up @ R[0].T, up_axis=1)
    moved = R[0] @ F[0]  # (24, 3, 3)
    d = torch.cdist(moved.reshape(24, 9), G[0].reshape(24, 9))
    assert d.min(1).values.max() < 1e-4  # the same 24 frames, up to order
    # keep_upright: a tilted frame is brought back to gravity, its yaw kept
    tilt = torch.from_numpy(random_rotations(1, "so3", np.random.default_rng(1))).float()
    Q = keep_upright(F[:, 3] @ (0.9 * torch.eye(3) + 0.1 * tilt[0]), up, up_axis=1)
    assert torch.allclose(Q[0, :, 1], up[0], atol=1e-5)
    assert torch.allclose(torch.linalg.det(Q), torch.ones(1), atol=1e-5)
    assert float((Q[0, :, 0] * F[0, 3, :, 0]).sum()) > 0.95
