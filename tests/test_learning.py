"""Learning the whole surface: the output basis, the closed-form linear baseline, the training schedule, held-out
markers, non-finite training, and a planted pose-dependent displacement recovered at soma train's defaults."""

import math

import numpy as np
import pytest
import torch

from test_model import at_markers, limb, limb_motion, one_torch_thread, planted_bulge  # noqa: F401 (fixture)

from soma_cli.model import basis, linear_fit, training
from soma_cli.model.training import held_out_landmarks
from soma_cli.model.losses import marker_interpolation
from soma_cli.model.schedule import Schedule, plateau_reached


def markered_limb(n_markers=150, seed=0, n_around=16, n_along=30):
    canonical = limb(n_around, n_along, n_markers, seed)
    canonical["p_bind"] = at_markers(canonical, canonical["skin"][None])[0]
    return canonical


SIGMA = 0.08
"""The planted bulge's width (m): its lobes span about 4 marker spacings of the 150-marker limb, which random
markers sample well enough to interpolate (at test_model's 4 cm the lobes are 2 spacings: 0.43 relative error
for the best interpolant of the noise-free field)."""


def planted_residuals(canonical, n_frames, seed, noise=0.0005, missing=0.2):
    """Residuals of the planted bulge at the markers, and the planted field itself (T, N, 3)."""
    theta, features, transforms = limb_motion(canonical, n_frames, seed)
    field = planted_bulge(canonical, theta, sigma=SIGMA)
    truth = at_markers(canonical, field)
    rng = np.random.default_rng(seed + 1000)
    mask = rng.random(truth.shape[:2]) > missing
    delta = truth + rng.normal(0, noise, truth.shape)
    delta[~mask] = np.nan
    return features, delta, mask, transforms, field


# ---------------------------------------------------------------------------------------------------------
# the output basis


def test_basis_takes_its_control_values_and_keeps_anchors_at_zero():
    canonical = markered_limb()
    landmarks = np.flatnonzero(canonical["p_bind"][:, 0] < 0.25)  # the upper arm: the forearm is unmarked
    matrix, controls, anchors = basis.output_basis(canonical, landmarks, spacing=0.02, reach=0.1)
    assert set(controls) <= set(landmarks) and 0 < len(controls) <= len(landmarks)
    points = basis.landmark_positions(canonical["skin"], canonical["faces"], canonical["marker_face"],
                                      canonical["marker_bary"])
    gaps = np.linalg.norm(points[controls][:, None] - points[controls][None], axis=-1)
    assert gaps[~np.eye(len(controls), dtype=bool)].min() >= 0.02  # thinned to the spacing
    interpolation = marker_interpolation(canonical["faces"][canonical["marker_face"]], canonical["marker_bary"],
                                         len(canonical["skin"])).csr
    at_controls = (interpolation @ matrix)[controls].toarray()
    np.testing.assert_allclose(at_controls, np.eye(len(controls)), atol=2e-3)  # 1 at its own, 0 at the others
    distance = basis.distance_to_points(canonical["skin"], canonical["faces"], canonical["marker_face"][landmarks],
                                        points[landmarks])
    assert len(anchors) > 0 and np.all(distance[anchors] > 0.1)
    assert np.all(canonical["skin"][anchors, 0] > 0.3) and np.any(canonical["skin"][anchors, 0] < 0.4)
    assert abs(matrix[anchors]).sum() == 0  # the anchors keep the LBS motion


def test_default_reach_is_four_marker_spacings_at_most_a_quarter_metre():
    def brute(points):
        d = np.linalg.norm(points[:, None] - points[None], axis=-1)
        np.fill_diagonal(d, np.inf)
        return min(basis.REACH_M, basis.REACH_SPACINGS * np.median(d.min(axis=1)))

    sparse, dense = markered_limb(40, seed=1), markered_limb(600, seed=1)
    points = {name: basis.landmark_positions(c["skin"], c["faces"], c["marker_face"], c["marker_bary"])
              for name, c in (("sparse", sparse), ("dense", dense))}
    reach_sparse = basis.default_reach(sparse, np.arange(40))
    reach_dense = basis.default_reach(dense, np.arange(600))
    assert reach_dense == pytest.approx(brute(points["dense"]), rel=1e-9)
    assert reach_dense < reach_sparse <= basis.REACH_M
    # a suit's landmarks are its markers' corners, four to a marker: the spacing is the markers' centres'
    dense["suit_markers"] = np.zeros((150, 2), np.int32)
    centres = points["dense"].reshape(150, 4, 3).mean(axis=1)
    assert basis.default_reach(dense, np.arange(600)) == pytest.approx(brute(centres), rel=1e-9)
    assert basis.default_reach(dense, np.arange(4)) == basis.REACH_M  # one marker: no spacing to measure


def test_distance_along_the_surface_of_a_tube():
    canonical = markered_limb()
    skin, faces = canonical["skin"], canonical["faces"]
    start = np.flatnonzero(np.isclose(skin[:, 0], 0.0))[:1]
    face = np.flatnonzero((faces == start[0]).any(axis=1))[:1]
    distance = basis.distance_to_points(skin, faces, face, skin[start])
    # along the tube's axis the path runs along edges parallel to it: its length is the axial distance
    same_angle = np.isclose(skin[:, 1], skin[start[0], 1]) & np.isclose(skin[:, 2], skin[start[0], 2])
    np.testing.assert_allclose(distance[same_angle], skin[same_angle, 0], atol=1e-9)
    assert np.all(distance >= np.linalg.norm(skin - skin[start], axis=1) - 1e-12)  # never shorter than straight


def test_basis_interpolates_a_smooth_field_between_markers():
    """The field of a smooth bulge given at 120 landmarks is recovered at 30 others (never seen) within 25%
    (measured: 17%)."""
    canonical = markered_limb(150)
    train, held = np.arange(120), np.arange(120, 150)
    matrix, controls, _ = basis.output_basis(canonical, train, reach=1.0)
    field = planted_bulge(canonical, np.array([np.pi / 2]), sigma=SIGMA)[0]  # (N, 3)
    values = at_markers(canonical, field[None])[0]
    interpolation = marker_interpolation(canonical["faces"][canonical["marker_face"]], canonical["marker_bary"],
                                         len(canonical["skin"])).csr
    g = (interpolation @ matrix)[train].toarray()
    coefficients = np.linalg.lstsq(g, values[train], rcond=None)[0]
    predicted = interpolation[held] @ (matrix @ coefficients)
    relative = np.linalg.norm(predicted - values[held]) / np.linalg.norm(values[held])
    print(f"held-out landmarks: relative error {relative:.3f}")
    assert relative < 0.25


# ---------------------------------------------------------------------------------------------------------
# the closed-form linear baseline


def test_ridge_coefficients_equal_a_direct_least_squares_solve():
    rng = np.random.default_rng(3)
    n_frames, n_features, n_landmarks = 60, 7, 5
    features = rng.normal(size=(n_frames, n_features))
    truth = rng.normal(size=(n_landmarks, n_features + 1, 3))
    delta = linear_fit.landmark_predictions(truth, features) + rng.normal(0, 0.1, (n_frames, n_landmarks, 3))
    mask = rng.random((n_frames, n_landmarks)) > 0.3
    mask[:, 1] = mask[:, 0]  # two landmarks sharing their visibility share a decomposition
    delta[~mask] = np.nan
    alpha = 2.5
    fitted = linear_fit.ridge_coefficients(features, delta, mask, np.arange(n_landmarks), (alpha,))[alpha]
    for k in range(n_landmarks):
        x, y = features[mask[:, k]], delta[mask[:, k], k]
        # ridge with an unpenalised bias: least squares on the centred data stacked over sqrt(alpha) I
        xc, yc = x - x.mean(0), y - y.mean(0)
        w = np.linalg.lstsq(np.vstack([xc, math.sqrt(alpha) * np.eye(n_features)]),
                            np.vstack([yc, np.zeros((n_features, 3))]), rcond=None)[0]
        bias = y.mean(0) - x.mean(0) @ w
        np.testing.assert_allclose(fitted[k, :n_features], w, atol=1e-10)
        np.testing.assert_allclose(fitted[k, n_features], bias, atol=1e-10)
    # no regularisation: the ordinary least-squares fit with a bias column
    plain = linear_fit.ridge_coefficients(features, delta, mask, np.arange(n_landmarks), (0.0,))[0.0]
    x1 = np.c_[features[mask[:, 3]], np.ones(mask[:, 3].sum())]
    np.testing.assert_allclose(plain[3], np.linalg.lstsq(x1, delta[mask[:, 3], 3], rcond=None)[0], atol=1e-9)


def test_local_columns_are_a_landmarks_skinning_joints_and_their_parents():
    parents = np.array([-1, 0, 1, 2, 1])  # root -> spine -> arm -> hand, spine -> head
    weights = np.array([[0.0, 0.0, 0.7, 0.3, 0.0],   # on the arm and the hand
                        [1.0, 0.0, 0.0, 0.0, 0.0],   # on the root alone (it has no features)
                        [0.0, 0.0, 0.0, 0.0, 1.0]])  # on the head
    def joints(levels):
        columns = linear_fit.local_feature_columns(weights, parents, levels)
        assert columns.shape == (3, 9 * 4)
        blocks = columns.reshape(3, 4, 9)
        assert (blocks.all(-1) == blocks.any(-1)).all()  # whole joints
        return [sorted(int(j) + 1 for j in np.flatnonzero(row)) for row in blocks.any(-1)]
    assert joints(0) == [[2, 3], [], [4]]
    assert joints(1) == [[1, 2, 3], [], [1, 4]]
    assert joints(3) == [[1, 2, 3], [], [1, 4]]
    assert joints(None) == [[1, 2, 3, 4]] * 3


def test_local_ridge_is_the_direct_solve_on_the_landmarks_own_features():
    rng = np.random.default_rng(6)
    n_frames, n_features, n_landmarks = 80, 18, 4
    features = rng.normal(size=(n_frames, n_features))
    delta = rng.normal(size=(n_frames, n_landmarks, 3))
    mask = rng.random((n_frames, n_landmarks)) > 0.2
    delta[~mask] = np.nan
    columns = np.zeros((n_landmarks, n_features), bool)
    columns[0, :9] = columns[1, 9:] = columns[2, :] = True  # landmark 3 sees none: its mean alone
    alpha = 0.7
    fitted = linear_fit.ridge_coefficients(features, delta, mask, np.arange(n_landmarks), (alpha,), columns)[alpha]
    for k in range(n_landmarks):
        seen = np.flatnonzero(columns[k])
        x, y = features[mask[:, k]][:, seen], delta[mask[:, k], k]
        xc, yc = x - x.mean(0), y - y.mean(0)
        w = np.linalg.lstsq(np.vstack([xc, math.sqrt(alpha) * np.eye(len(seen))]),
                            np.vstack([yc, np.zeros((len(seen), 3))]), rcond=None)[0]
        np.testing.assert_allclose(fitted[k, seen], w, atol=1e-10)
        np.testing.assert_allclose(fitted[k, n_features], y.mean(0) - x.mean(0) @ w, atol=1e-10)
        unseen = np.setdiff1d(np.arange(n_features), seen)
        assert (fitted[k, unseen] == 0).all()


def test_a_local_fit_does_not_give_one_joints_bulge_to_a_joint_moving_with_it():
    """Two joints that move together in training (a curl bends the back with the elbow): a landmark moved by
    the first alone is fitted on its own joint's features and predicted right when the second moves alone;
    the global fit splits the effect between them and predicts a bulge where there is none."""
    rng = np.random.default_rng(7)
    n_frames = 200
    a = rng.uniform(0, 1, n_frames)
    train = np.zeros((n_frames, 18))
    train[:, 0] = a
    train[:, 9] = a + rng.normal(0, 0.01, n_frames)  # the coupled joint
    gain = np.array([0.0, 0.01, 0.0])  # 1 cm per unit of joint 1's feature 0
    delta = (train[:, 0, None] * gain)[:, None, :] + rng.normal(0, 2e-4, (n_frames, 1, 3))
    mask = np.ones((n_frames, 1), bool)
    test = np.zeros((50, 18))
    test[:, 9] = np.linspace(0, 1, 50)  # the coupled joint moves alone: no displacement
    errors = {}
    for name, columns in {"local": np.r_[np.ones(9, bool), np.zeros(9, bool)][None], "global": None}.items():
        fit = linear_fit.fit_landmarks(train, delta, mask, np.arange(1), columns=columns)
        errors[name] = np.linalg.norm(linear_fit.landmark_predictions(fit.coefficients, test), axis=-1).max()
    print(f"largest false bulge: local {errors['local'] * 1e3:.2f} mm, global {errors['global'] * 1e3:.2f} mm")
    assert errors["local"] < 5e-4 < 1e-3 < errors["global"]  # measured: 0.13 and 1.93 mm


def test_alpha_is_chosen_by_the_validation_error():
    rng = np.random.default_rng(4)
    features = rng.normal(size=(200, 20))
    truth = rng.normal(size=(6, 21, 3)) * 0.01

    def data(noise):
        delta = linear_fit.landmark_predictions(truth, features) + rng.normal(0, noise, (200, 6, 3))
        return delta, np.ones((200, 6), bool)

    quiet = linear_fit.fit_landmarks(features, *data(1e-5), np.arange(6))
    noisy = linear_fit.fit_landmarks(features, *data(0.2), np.arange(6))
    assert quiet.alpha < noisy.alpha  # more noise, more regularisation
    assert quiet.validation_mm[quiet.alpha] == min(quiet.validation_mm.values())
    assert set(quiet.validation_mm) == set(linear_fit.ALPHAS)


def test_closed_form_linear_model_recovers_a_linear_field_over_the_surface():
    """A displacement field linear in the pose features and smooth over the limb: fitted in closed form from
    120 of 150 landmarks, it is recovered on the held-out 30 and at the vertices near markers."""
    canonical = markered_limb(150)
    theta, features, transforms = limb_motion(canonical, 200, 1)
    shape = planted_bulge(canonical, np.array([np.pi / 2]), sigma=SIGMA)[0] / 0.01  # (N, 3), unit amplitude
    gain = np.random.default_rng(5).normal(size=features.shape[1]) * 0.004
    field = (features @ gain)[:, None, None] * shape[None]  # (T, N, 3)
    delta = at_markers(canonical, field)
    mask = np.ones(delta.shape[:2], bool)
    train = np.arange(120)
    model, config, _ = training.new_model(canonical, ["root", "elbow", "wrist"], architecture="linear",
                                          landmarks=train, reach=1.0)
    source = training.InMemoryResiduals(features, delta, mask, transforms)
    record = linear_fit.fit_linear_model(model, source, canonical, train)
    assert record["alpha"] in linear_fit.ALPHAS
    with torch.no_grad():
        d_musc, d_res = (x.numpy() for x in model(torch.as_tensor(features, dtype=torch.float32)))
    assert np.abs(d_res).max() == 0  # the skin rides on the muscle layer
    predicted = at_markers(canonical, d_musc)
    held = np.arange(120, 150)
    relative = np.linalg.norm(predicted[:, held] - delta[:, held]) / np.linalg.norm(delta[:, held])
    near = np.linalg.norm(d_musc - field) / np.linalg.norm(field)
    print(f"held-out landmarks {relative:.3f}, all vertices {near:.3f} (relative error)")
    assert relative < 0.25 and near < 0.35


# ---------------------------------------------------------------------------------------------------------
# the schedule


def test_plateau_is_read_off_the_monitored_curve():
    assert not plateau_reached([5, 4, 3, 2, 1], 3, 0.01)
    assert plateau_reached([5, 4, 3, 2.999, 2.998, 3.1], 3, 0.01)
    assert not plateau_reached([5, 4, 3], 3, 0.01)  # too short to tell
    schedule = Schedule(warmup_steps=10, factor=0.5)
    assert training._learning_rate(schedule, 1e-3, 0, 0) == pytest.approx(1e-4)
    assert training._learning_rate(schedule, 1e-3, 50, 0) == pytest.approx(1e-3)
    assert training._learning_rate(schedule, 1e-3, 50, 2) == pytest.approx(2.5e-4)
    assert training._learning_rate(Schedule(kind="epochs"), 1e-4, 0, 3) == 1e-4  # the paper's: constant


def test_held_out_markers_are_whole_markers_drawn_by_the_seed():
    bound = np.array([0, 1, 2, 3, 4, 5, 6, 8, 9, 10, 11, 13, 14, 15, 16, 17, 18, 19])  # marker 1 lacks corner 3
    held = held_out_landmarks(bound, 0.4, 0)
    markers = set(held // 4)
    assert len(markers) == 2 and all(set(bound[bound // 4 == m]) <= set(held) for m in markers)
    np.testing.assert_array_equal(held, held_out_landmarks(bound, 0.4, 0))
    assert any(not np.array_equal(held, held_out_landmarks(bound, 0.4, s)) for s in range(1, 6))
    assert held_out_landmarks(bound, 0.0, 0).size == 0


def test_the_digest_casts_each_template_array_to_the_dtype_its_canonical_store_holds():
    """model.checkpoint's copy of the dtypes (the core reads no format) against the canonical schema, and a
    template's digest unchanged by reading its float arrays as float64 and its integers as int64."""
    from soma_cli.formats.store import SCHEMAS
    from soma_cli.model.checkpoint import TEMPLATE_DTYPES, canonical_digest

    assert TEMPLATE_DTYPES == {name: str(np.dtype(spec.dtype)) for name, spec in SCHEMAS["canonical"].arrays.items()}
    canonical = markered_limb(20)
    stored = {k: np.asarray(v).astype(TEMPLATE_DTYPES[k]) for k, v in canonical.items() if k in TEMPLATE_DTYPES}
    widened = {k: v.astype(np.float64 if v.dtype.kind == "f" else np.int64) for k, v in stored.items()}
    assert canonical_digest(widened) == canonical_digest(stored)
    assert canonical_digest(dict(stored, p_bind=stored["p_bind"] + 1e-3)) != canonical_digest(stored)


def test_a_non_finite_loss_stops_training_with_the_step_named(tmp_path):
    canonical = markered_limb(60)
    features, delta, mask, transforms, _ = planted_residuals(canonical, 40, 2)
    features[25:] = np.nan  # what a damaged chunk would feed
    model, config, _ = training.new_model(canonical, ["root", "elbow", "wrist"], seed=0)
    source = training.InMemoryResiduals(features, delta, mask, transforms, chunk_frames=20)
    with pytest.raises(training.TrainingError, match=r"step \d+ \(epoch 1\): .* is not finite") as raised:
        training.train(model, source, canonical, config, schedule=Schedule(max_steps=10), batch_size=8,
                       checkpoint_dir=tmp_path)
    assert raised.value.exit_code == 1 and "\n" not in str(raised.value)  # the CLI: one line, exit 1
    assert training.latest_checkpoint(tmp_path) is None  # the failing round is not checkpointed


def test_a_non_finite_gradient_under_a_finite_loss_stops_training(tmp_path):
    """The gradient check rides on the clipping's norm: one NaN in one parameter's gradient is enough."""
    canonical = markered_limb(60)
    features, delta, mask, transforms, _ = planted_residuals(canonical, 40, 2)
    model, config, _ = training.new_model(canonical, ["root", "elbow", "wrist"], seed=0)
    weight = next(p for p in model.parameters() if p.requires_grad and p.dim() == 2)
    weight.register_hook(lambda grad: torch.where(torch.arange(grad.numel()).view_as(grad) == 7,
                                                  torch.full_like(grad, float("nan")), grad))
    source = training.InMemoryResiduals(features, delta, mask, transforms, chunk_frames=20)
    with pytest.raises(training.TrainingError, match=r"step 1 \(epoch 1\): gradient is not finite"):
        training.train(model, source, canonical, config, schedule=Schedule(max_steps=10), batch_size=8,
                       checkpoint_dir=tmp_path)
    assert training.latest_checkpoint(tmp_path) is None


def test_soma_trains_a_planted_bulge_to_convergence_at_its_defaults(capsys):
    """soma train's defaults (the U-Net through the output basis, the plateau schedule from its peak rate,
    the priors on 32 frames of each batch, E_mag): a pose-driven bulge of up to 1 cm seen at 120 of 150
    markers (20% missing, 0.5 mm noise) is recovered on held-out frames at the held-out markers and over
    the whole limb, and training ends on a plateau.

    The limb's mesh has 1 cm edges: the paper's E_stretch charges a strain e of an edge of length h as
    (e h)^2 against E_data's squared marker error, so at its weights (1000 against 50) a radial bulge a on a
    limb of radius R costs about 10 (h / R)^2 times its data term: 1.6 on test_model's 2 cm edges, where
    the fit keeps less than half of the bulge, 0.4 here."""
    canonical = markered_limb(150, n_around=32, n_along=60)  # 1 cm edges: see the docstring
    train_landmarks = np.arange(120)
    features, delta, mask, transforms, _ = planted_residuals(canonical, 384, 1)
    test_features, test_delta, test_mask, test_transforms, test_field = planted_residuals(canonical, 128, 2)
    model, config, _ = training.new_model(canonical, ["root", "elbow", "wrist"], landmarks=train_landmarks, seed=0)
    from soma_cli.model.schedule import DEFAULT_LR, PRIOR_FRAMES

    torch.manual_seed(0)
    history, record = training.fit(model, training.InMemoryResiduals(features, delta, mask, transforms), canonical,
                                   config, lr=DEFAULT_LR, seed=0, landmarks=train_landmarks, prior_frames=PRIOR_FRAMES)
    assert record["linear_start"]["alpha"] > 0 and record["validation_frames"].startswith("every fifth block")
    with torch.no_grad():
        d_musc, d_res = (x.numpy().astype(np.float64)
                         for x in model(torch.as_tensor(test_features, dtype=torch.float32)))
    d_skin = d_musc + d_res
    held = np.arange(120, 150)
    truth_held = at_markers(canonical, test_field)[:, held]
    at_held = at_markers(canonical, d_skin)[:, held]
    held_error = np.linalg.norm(at_held - truth_held) / np.linalg.norm(truth_held)
    surface_error = np.linalg.norm(d_skin - test_field) / np.linalg.norm(test_field)
    muscle_error = np.linalg.norm(d_musc - test_field) / np.linalg.norm(test_field)
    last = history[-1]
    with capsys.disabled():
        print(f"\n  {last['step']} steps, stop {last['stop']}, converged {last['converged']}; relative errors: "
              f"held-out markers {held_error:.3f}, skin over the limb {surface_error:.3f}, muscle layer "
              f"{muscle_error:.3f} (LBS 1.0)")
    assert last["converged"] and last["stop"] == "plateau"
    # measured: 0.55, 0.58, 0.64; the closed-form start alone (no priors) is at 0.17: the priors keep the rest
    assert held_error < 0.65 and surface_error < 0.65 and muscle_error < 0.75


def test_frame_split_parts_are_disjoint_blocks_covering_every_frame():
    features = np.arange(130, dtype=np.float32)[:, None].repeat(3, 1)
    delta = np.zeros((130, 2, 3), np.float32)
    source = training.InMemoryResiduals(features, delta, np.ones((130, 2), bool), np.tile(np.eye(4), (130, 1, 1, 1)),
                                        chunk_frames=40)
    parts = {p: training.FrameSplit(source, p, block=10, every=5) for p in ("training", "validation")}
    assert training.split_block(130) == 13 and training.split_block(1000) == 25 and training.split_block(5) == 1
    seen = {p: np.concatenate([s.read_chunk(i).features[:, 0] for i in range(len(s.chunk_lengths()))])
            for p, s in parts.items()}
    np.testing.assert_array_equal(np.sort(np.concatenate(list(seen.values()))), np.arange(130))
    np.testing.assert_array_equal(seen["validation"], np.r_[40:50, 90:100])  # the fifth block of each five
    assert sum(parts["training"].chunk_lengths()) == 110


def test_small_sources_are_read_once():
    reads = []

    class Counting(training.InMemoryResiduals):
        def read_chunk(self, index):
            reads.append(index)
            return super().read_chunk(index)

    source = Counting(np.zeros((30, 5)), np.zeros((30, 2, 3)), np.ones((30, 2), bool), np.tile(np.eye(4), (30, 1, 1, 1)),
                      chunk_frames=10)
    kept = training.cached(source)
    for _ in range(3):
        for i in range(3):
            kept.read_chunk(i)
    assert sorted(reads) == [0, 1, 2]
    assert training.cached(source, budget=100) is source  # too big for the budget: read every time
