"""Target assignment on hand-made grasp layouts (image 64 px, strides 8/16/32, anchors 32/64/128
px)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from graspformer_jax import geometry
from graspformer_jax.configs import ObjectiveConfig
from graspformer_jax.objective.targets import angle_to_bin_jnp, assign_targets

S = 64
N_BINS = 18

# The hand-made cases run jitted, as training does (eager, each op compiles on its own: tens of
# seconds); test_runs_under_jit_and_matches_eager checks that both give the same targets.
_assign_jitted = jax.jit(assign_targets, static_argnames=(
    "image_size", "strides", "anchor_scale", "n_angle_bins", "cfg"))


def _assign(grasps, count=None, classes=None, valid=None, **cfg_kw):
    g = np.asarray(grasps, np.float32).reshape(1, -1, 5)
    count = np.array([g.shape[1]] if count is None else [count], np.int32)
    classes = np.zeros(g.shape[:2], np.int32) if classes is None else np.asarray([classes])
    return _assign_jitted(
        g, count, classes, image_size=S, strides=(8, 16, 32), anchor_scale=4.0,
        n_angle_bins=N_BINS, cfg=ObjectiveConfig(**cfg_kw),
        valid=None if valid is None else np.array([valid]),
    )


def _positive_cells(level):
    return {tuple(int(v) for v in rc) for rc in np.argwhere(np.asarray(level.positive[0]) > 0)}


def test_single_grasp_own_cell_only_with_radius_half():
    t = _assign([[20.0, 20.0, 30.0, 30.0, 0.3]], pos_radius=0.5)
    # sqrt(30*30) = 30 is nearest (log scale) to the s8 anchor 32: only s8 gets it.
    assert _positive_cells(t["s8"]) == {(2, 2)}  # cell rows/cols 16..24 hold (20, 20)
    assert _positive_cells(t["s16"]) == set() and _positive_cells(t["s32"]) == set()
    np.testing.assert_allclose(t["s8"].box[0, 2, 2], [20, 20, 30, 30])
    assert int(t["s8"].angle_bin[0, 2, 2]) == int(geometry.angle_to_bin(0.3, N_BINS))
    assert int(t["s8"].grasp_index[0, 2, 2]) == 0
    assert int(t["s8"].grasp_index[0, 0, 0]) == -1
    np.testing.assert_allclose(np.asarray(t["s8"].box[0, 0, 0]), 0.0)


def test_radius_one_and_a_half_gives_three_by_three():
    t = _assign([[20.0, 20.0, 30.0, 30.0, 0.0]], pos_radius=1.5)
    expected = {(r, c) for r in (1, 2, 3) for c in (1, 2, 3)}
    assert _positive_cells(t["s8"]) == expected
    for r, c in expected:  # every positive cell regresses the same grasp
        np.testing.assert_allclose(t["s8"].box[0, r, c], [20, 20, 30, 30])


def test_level_by_size():
    t = _assign([[32.0, 32.0, 60.0, 60.0, 0.0]], pos_radius=0.5)  # sqrt = 60 -> anchor 64 (s16)
    assert _positive_cells(t["s8"]) == set()
    assert _positive_cells(t["s16"]) == {(2, 2)}  # 32 lies on a border: floor -> cell 2
    assert _positive_cells(t["s32"]) == set()
    t = _assign([[40.0, 40.0, 200.0, 100.0, 0.0]], pos_radius=0.5)  # sqrt = 141 -> 128 (s32)
    assert _positive_cells(t["s32"]) == {(1, 1)}


def test_all_levels_mode():
    t = _assign([[20.0, 20.0, 30.0, 30.0, 0.0]], pos_radius=0.5, level_assignment="all")
    assert _positive_cells(t["s8"]) == {(2, 2)}
    assert _positive_cells(t["s16"]) == {(1, 1)}
    assert _positive_cells(t["s32"]) == {(0, 0)}


def test_collision_nearest_centre_wins():
    a = [20.0, 20.0, 30.0, 30.0, 0.0]
    b = [30.0, 20.0, 30.0, 30.0, 1.0]
    t = _assign([a, b], pos_radius=1.5)
    idx = np.asarray(t["s8"].grasp_index[0])
    # Column centres 12, 20, 28, 36: a is at 20, b at 30 (cells: a covers cols 1-3, b cols 2-4).
    assert idx[2, 1] == 0 and idx[2, 2] == 0  # distance to a 1.0 / 0.0 cells, to b 2.25 / 1.25
    assert idx[2, 3] == 1 and idx[2, 4] == 1  # distance to a 1.0 / 2.0, to b 0.25 / 0.75
    assert int(t["s8"].angle_bin[0, 2, 4]) == int(geometry.angle_to_bin(1.0, N_BINS))


def test_collision_exact_tie_goes_to_lower_index():
    a = [20.0, 20.0, 30.0, 30.0, 0.0]
    b = [36.0, 20.0, 30.0, 30.0, 0.5]  # column 3 (centre 28) is 1 cell from both
    assert int(_assign([a, b], pos_radius=1.5)["s8"].grasp_index[0, 2, 3]) == 0
    t = _assign([b, a], pos_radius=1.5)
    assert int(t["s8"].grasp_index[0, 2, 3]) == 0
    np.testing.assert_allclose(t["s8"].box[0, 2, 3], b[:4])


def test_padding_rows_and_invalid_images_are_ignored():
    a = [20.0, 20.0, 30.0, 30.0, 0.0]
    far = [52.0, 52.0, 30.0, 30.0, 0.0]
    t = _assign([a, far], count=1, pos_radius=0.5)
    assert _positive_cells(t["s8"]) == {(2, 2)}
    for level in t.values():  # every level sees all the image's grasps, padding marked
        np.testing.assert_array_equal(np.asarray(level.image_grasps[0]), [a, far])
        np.testing.assert_array_equal(np.asarray(level.image_real), [[1.0, 0.0]])
    t = _assign([a, far], valid=False, pos_radius=0.5)
    for level in t.values():
        assert float(level.positive.sum()) == 0.0 and float(level.cell_weight.sum()) == 0.0


def test_ignore_ring_has_zero_confidence_weight():
    t = _assign([[20.0, 20.0, 30.0, 30.0, 0.0]], pos_radius=0.5, ignore_radius=1.5)
    w = np.asarray(t["s8"].cell_weight[0])
    ring = {(r, c) for r in (1, 2, 3) for c in (1, 2, 3)} - {(2, 2)}
    assert {tuple(int(v) for v in rc) for rc in np.argwhere(w == 0)} == ring
    assert w[2, 2] == 1.0 and w[0, 0] == 1.0


def test_classes_are_carried():
    t = _assign([[20.0, 20.0, 30.0, 30.0, 0.0], [44.0, 44.0, 30.0, 30.0, 0.0]],
                classes=[3, 7], pos_radius=0.5)
    assert int(t["s8"].category[0, 2, 2]) == 3 and int(t["s8"].category[0, 5, 5]) == 7


def test_runs_under_jit_and_matches_eager():
    rng = np.random.default_rng(0)
    g = np.concatenate([rng.uniform(0, S, (2, 6, 2)), rng.uniform(10, 40, (2, 6, 2)),
                        rng.uniform(-2, 2, (2, 6, 1))], axis=-1).astype(np.float32)
    count = np.array([6, 3], np.int32)
    classes = np.zeros((2, 6), np.int32)
    kw = dict(image_size=S, strides=(8, 16, 32), anchor_scale=4.0, n_angle_bins=N_BINS,
              cfg=ObjectiveConfig())
    eager = assign_targets(g, count, classes, **kw)
    jitted = jax.jit(lambda a, b, c: assign_targets(a, b, c, **kw))(g, count, classes)
    for name in eager:
        for x, y in zip(jax.tree_util.tree_leaves(eager[name]),
                        jax.tree_util.tree_leaves(jitted[name]), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="grasps must be"):
        assign_targets(np.zeros((1, 5)), np.zeros(1), np.zeros((1, 1)), image_size=S,
                       anchor_scale=4.0, n_angle_bins=N_BINS, cfg=ObjectiveConfig())
    with pytest.raises(ValueError, match="not a multiple"):
        assign_targets(np.zeros((1, 1, 5)), np.zeros(1), np.zeros((1, 1)), image_size=60,
                       anchor_scale=4.0, n_angle_bins=N_BINS, cfg=ObjectiveConfig())


@pytest.mark.parametrize("n_bins", [6, 18, 36])
def test_angle_to_bin_jnp_equals_geometry(n_bins):
    rng = np.random.default_rng(n_bins)
    theta = rng.uniform(-3 * np.pi, 3 * np.pi, 20000).astype(np.float32)
    # float32 vs float64 may differ within rounding of a bin edge: keep angles away from edges.
    width = np.pi / n_bins
    pos = np.mod(theta.astype(np.float64) + np.pi / 2, np.pi) / width
    theta = theta[np.abs(pos - np.round(pos)) > 1e-4]
    centres = geometry.bin_to_angle(np.arange(n_bins), n_bins).astype(np.float32)
    theta = np.concatenate([theta, centres, centres + np.float32(np.pi)])
    ours = np.asarray(angle_to_bin_jnp(jnp.asarray(theta), n_bins))
    ref = geometry.angle_to_bin(theta.astype(np.float64), n_bins)
    np.testing.assert_array_equal(ours, ref)
    assert ours.dtype == np.int32


def test_clip_box_centre_moves_neighbour_targets_into_their_cell():
    t = _assign([[21.0, 19.0, 30.0, 10.0, 0.0]], pos_radius=1.5, clip_box_centre=True,
                box_centre_margin=0.125)
    box = np.asarray(t["s8"].box[0])
    np.testing.assert_allclose(box[2, 2], [21, 19, 30, 10])  # own cell (16..24): unchanged
    np.testing.assert_allclose(box[2, 1], [15, 19, 30, 10])  # cell 8..24 -> 8 + 8 - 1 = 15
    np.testing.assert_allclose(box[1, 3], [25, 15, 30, 10])  # x -> 24 + 1, y -> 16 - 1
    np.testing.assert_allclose(box[3, 3], [25, 25, 30, 10])


def _assign_with_negatives(grasps, negatives, **cfg_kw):
    g = np.asarray(grasps, np.float32).reshape(1, -1, 5)
    n = np.asarray(negatives, np.float32).reshape(1, -1, 5)
    padded = np.concatenate([n, np.zeros((1, 2, 5), np.float32)], axis=1)  # 2 padding rows
    return _assign_jitted(
        g, np.array([g.shape[1]], np.int32), np.zeros(g.shape[:2], np.int32), image_size=S,
        strides=(8, 16, 32), anchor_scale=4.0, n_angle_bins=N_BINS,
        cfg=ObjectiveConfig(**cfg_kw), negatives=(padded, np.array([n.shape[1]], np.int32)))


def _cells(mask):
    return {tuple(int(v) for v in rc) for rc in np.argwhere(np.asarray(mask[0]) > 0)}


def test_hard_negatives_are_the_cells_a_negative_would_claim_minus_the_positives():
    # positive at (20, 20) claims the s8 3x3 block rows/cols 1..3; the negative at (36, 20)
    # (cell row 2, col 4) claims rows 1..3 x cols 3..5, of which col 3 is positive
    t = _assign_with_negatives([[20.0, 20.0, 30.0, 30.0, 0.0]],
                               [[36.0, 20.0, 30.0, 30.0, 1.0]], pos_radius=1.5)
    assert _cells(t["s8"].hard_negative) == {(r, c) for r in (1, 2, 3) for c in (4, 5)}
    assert not (np.asarray(t["s8"].hard_negative) * np.asarray(t["s8"].positive)).any()
    for name in ("s16", "s32"):  # the negative's size (30 px) puts it on s8 only
        assert not np.asarray(t[name].hard_negative).any()
    # a large negative (sqrt(60*60) -> the s16 anchor 64) marks s16 cells, own cell only
    t = _assign_with_negatives([[20.0, 20.0, 30.0, 30.0, 0.0]],
                               [[40.0, 40.0, 60.0, 60.0, 0.0]], pos_radius=0.5)
    assert _cells(t["s16"].hard_negative) == {(2, 2)}
    assert not np.asarray(t["s8"].hard_negative).any()


def test_hard_negatives_skip_ignored_cells_and_padding_rows():
    # ignore radius 2.5 around the positive at (20, 20): s8 cells rows/cols 0..4 are ignored,
    # so of the negative at (36, 20) (claims cols 3..5) only col 5 stays a hard negative
    t = _assign_with_negatives([[20.0, 20.0, 30.0, 30.0, 0.0]],
                               [[36.0, 20.0, 30.0, 30.0, 1.0]], pos_radius=1.5,
                               ignore_radius=2.5)
    assert _cells(t["s8"].hard_negative) == {(1, 5), (2, 5), (3, 5)}
    # the two zero padding rows (centre (0, 0), size 0) never mark cell (0, 0)
    t = _assign_with_negatives([[20.0, 20.0, 30.0, 30.0, 0.0]],
                               [[52.0, 52.0, 30.0, 30.0, 0.0]], pos_radius=0.5)
    assert _cells(t["s8"].hard_negative) == {(6, 6)}
