"""grid_learned (sc3k_core.inference.frame_grid): the cells' structure, exact rotation
equivariance of
the whole front-end for any eigenvector signs, the gravity prior, and the training terms that
never punish a frame the object's own symmetry makes equivalent."""
import numpy as np
import pytest
import torch

from sc3k_core.config import Config
from sc3k_core.geometry import octahedral_grid, random_rotations, rotation_angle_deg
from sc3k_core.inference.canonical import principal_frames
from sc3k_core.inference.frame_grid import (_matrix_key, _SIGNS, _variant_cells,
                                            proposal_looks)
from sc3k_core.inference.model import KeypointModel, ModelOutput
from sc3k_core.preprocess import model_input, prepare_cloud
from sc3k_core.training.losses import grid_frame_terms


@pytest.fixture(scope="module")
def model():
    cfg = Config()
    cfg.model.canonicalizer = "grid_learned"
    torch.manual_seed(0)
    m = KeypointModel(cfg.model)
    m.canonicalizer.template.normal_(0, 0.4)
    return m.eval()


def _unit(points: np.ndarray, n: int = 2048) -> torch.Tensor:
    x = torch.from_numpy(model_input(prepare_cloud(points), n, "fps",
                                     np.random.default_rng(0)).points)
    x = x - x.mean(0)
    return x / x.norm(dim=1).amax()


def test_the_grid_holds_the_24_axis_permutations_and_sign_flips_permute_its_cells():
    O, L = octahedral_grid(1152)
    assert len(O) == 24 and np.allclose(L[0], np.eye(3)) and 40 <= len(L) <= 60
    grid = (O[:, None] @ L[None]).reshape(-1, 3, 3)
    assert np.allclose(grid[::len(L)], O)  # every signed axis permutation is a cell
    cells = _variant_cells(O, len(L), proposal_looks(4))
    for k, D in enumerate(_SIGNS.numpy()):
        assert sorted(cells[k]) == list(range(len(grid)))  # a permutation of the cells
        # variant k's cell c' is the frame D @ grid[c'], which is the base cell cells[k][c']
        np.testing.assert_allclose(D @ grid, grid[cells[k]], atol=1e-12)


def test_the_24_looks_are_the_axis_permutations_and_permute_the_cells_too():
    O, L = octahedral_grid(1152)
    grid = (O[:, None] @ L[None]).reshape(-1, 3, 3)
    looks = proposal_looks(24)
    np.testing.assert_array_equal(looks[:4], _SIGNS.numpy())  # the sign flips first
    assert {_matrix_key(D) for D in looks} == {_matrix_key(o) for o in O}  # all of O, once each
    cells = _variant_cells(O, len(L), looks)
    for k, D in enumerate(looks):
        assert sorted(cells[k]) == list(range(len(grid)))
        np.testing.assert_allclose(D @ grid, grid[cells[k]], atol=1e-12)
    with pytest.raises(ValueError):
        proposal_looks(8)


@pytest.mark.parametrize("looks", [4, 24])
def test_24_looks_make_the_proposal_independent_of_the_order_of_the_axes(looks, bathtub_records):
    """The proposal from the principal frame P and from P with two axes swapped (P g, g in O:
    what near-equal extents can give another instance): the cells stand for the same frames
    (cell c of P g is base cell m(c) of P), and with 24 looks they get the same probabilities
    and residuals, to float32 rounding; with the 4 sign looks they do not (an untrained
    network: structure, not learning)."""
    cfg = Config()
    cfg.model.canonicalizer, cfg.model.proposal_variants = "grid_learned", looks
    torch.manual_seed(0)
    canon = KeypointModel(cfg.model).canonicalizer.eval()
    x = _unit(bathtub_records[0].points)[None]
    P = principal_frames(x)
    O, L = octahedral_grid(cfg.model.grid_points)
    g = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # x <-> y, in O
    m = torch.from_numpy(_variant_cells(O, len(L), g[None])[0])
    with torch.inference_mode():
        base = canon.propose(x, principal=P)
        swapped = canon.propose(x, principal=P @ torch.from_numpy(g).float())
    gap = (swapped.log_probs[0] - base.log_probs[0, m]).abs().max().item()
    if looks == 24:
        assert gap < 1e-4
        torch.testing.assert_close(swapped.residuals[0], base.residuals[0, m], atol=1e-5, rtol=0)
    else:
        assert gap > 1e-2


def test_a_24_look_model_trains_on_every_look_and_keeps_them_in_its_checkpoint(
        tmp_path, bathtub_records):
    """In training each cloud gets one look drawn from all 24 (64 copies of a cloud: more
    than the 4 sign looks' answers); a saved 24-look model loads with its 24 looks and
    proposes as before saving."""
    from sc3k_core.inference.model_io import load_model, save_model
    cfg = Config()
    cfg.model.canonicalizer, cfg.model.proposal_variants = "grid_learned", 24
    torch.manual_seed(0)
    model = KeypointModel(cfg.model)
    x = _unit(bathtub_records[0].points)[None].expand(64, -1, -1).contiguous()
    with torch.no_grad():
        rows = model.canonicalizer.train().propose(x).log_probs
    assert len(torch.unique(rows, dim=0)) > 4
    path = tmp_path / "looks24.safetensors"
    save_model(path, model.eval(), cfg, np.zeros((cfg.model.num_keypoints, 3)) + 0.1)
    loaded = load_model(path).model
    assert loaded.cfg.proposal_variants == 24 and len(loaded.canonicalizer.looks) == 24
    with torch.inference_mode():
        torch.testing.assert_close(loaded.canonicalizer.propose(x[:1]).log_probs,
                                   model.canonicalizer.propose(x[:1]).log_probs)


def test_the_frame_turns_with_the_cloud_exactly(model, bathtub_records):
    """Whatever signs the eigensolver gives a rotated copy's principal axes, the 4 sign looks
    are averaged cell by cell, so the chosen frame of the rotated copy is the rotation of the
    chosen frame (an untrained network: this is structure, not learning), to float32
    rounding (measured <= 0.02 degrees, from ICP's nearest neighbours; a wrong sign map gives
    tens of degrees)."""
    rng = np.random.default_rng(3)
    for rec in bathtub_records[:3]:
        x = _unit(rec.points)
        R = torch.from_numpy(random_rotations(4, "so3", rng)).float()
        with torch.inference_mode():
            base = model.canonicalizer(x[None]).rotation[0]
            turned = model.canonicalizer(x[None] @ R.transpose(1, 2)).rotation
        for Rk, Qk in zip(R, turned):
            assert rotation_angle_deg(Qk.double().numpy(), (Rk @ base).double().numpy()) < 0.05


def test_a_gravity_prior_keeps_the_frame_upright(model, bathtub_records):
    x = _unit(bathtub_records[0].points)[None]
    for up in ([0.0, 1.0, 0.0], [0.3, -0.2, 0.9]):
        u = torch.tensor([up])
        with torch.inference_mode():
            frame = model.canonicalizer(x, up=u)
        axis = frame.rotation[0, :, model.cfg.up_axis]
        np.testing.assert_allclose(axis.numpy(), (u[0] / u.norm()).numpy(), atol=1e-5)
        # only the identity and the turn about up are allowed
        assert torch.isinf(frame.logits[0, [1, 3]]).all()
        assert torch.isfinite(frame.logits[0, [0, 2]]).all()


def test_rescore_rates_the_four_turns_over_every_point(bundled_model_path, bathtub_records):
    """The bundled grid_learned model: rescore re-rates the 4 turned frames by their mean score
    over the interleaved 256-point subsets of the network input (every point once), 0 keeps
    the first strided subset's scores, and the choice still turns with the cloud."""
    from sc3k_core.inference.canonical import candidate_clouds
    from sc3k_core.inference.model_io import load_model
    canon = load_model(bundled_model_path).model.canonicalizer
    n = 2 * canon.cfg.score_points
    rng = np.random.default_rng(5)
    for rec in bathtub_records[:2]:
        x = _unit(rec.points)[None]
        S = x.shape[1] // n
        with torch.inference_mode():
            first, rated = canon(x), canon(x, rescore=4)
            mean = torch.stack([canon.frame_head(candidate_clouds(x[:, s::S], rated.candidates,
                                                                  n)) for s in range(S)]).mean(0)
            R = torch.from_numpy(random_rotations(1, "so3", rng)).float()
            turned = canon(x @ R.transpose(1, 2), rescore=4)
        torch.testing.assert_close(first.logits, canon.frame_head(
            candidate_clouds(x, first.candidates, n)))
        torch.testing.assert_close(rated.logits, mean)
        assert rotation_angle_deg(turned.rotation[0].double().numpy(),
                                  (R[0] @ rated.rotation[0]).double().numpy()) < 0.05


def test_training_terms_count_every_symmetric_equivalent_as_right(model, bathtub_records):
    """A frame its own 180-degree turn about y makes equivalent: with sym[y] the proposal's
    cross-entropy is lower when the turned frame's cell holds the probability, and the
    verifier is not punished for choosing the turn."""
    x = _unit(bathtub_records[0].points)[None]
    R = torch.eye(3)[None]
    model.train()
    try:
        out = model(x, None, R, True)
    finally:
        model.eval()
    grid = model.canonicalizer.grid
    prop = out.frame_proposal
    cells = prop.principal[:, None] @ grid[None]
    turned = R @ torch.diag(torch.tensor([-1.0, 1.0, -1.0]))  # 180 degrees about y
    t_cell = int(torch.einsum("bgij,bij->bg", cells, turned).argmax())
    peaked = torch.full_like(prop.log_probs, -30.0)
    peaked[0, t_cell] = 0.0  # all the probability on the turned frame's cell
    fake = out._replace(frame_proposal=prop._replace(log_probs=peaked.log_softmax(1)),
                        frame_logits=torch.tensor([[-9.0, -9.0, 9.0, -9.0]]))
    none = torch.zeros(1, 3, dtype=torch.bool)
    sym_y = torch.tensor([[False, True, False]])
    strict, free = grid_frame_terms(fake, R, none, grid), grid_frame_terms(fake, R, sym_y, grid)
    assert strict["frame"] > 20.0 and free["frame"] < 1e-3
    assert strict["turn"] > 10.0 and free["turn"] < 1e-3
    assert isinstance(out, ModelOutput) and torch.isfinite(strict["frame_res"])
