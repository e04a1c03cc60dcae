"""Decoding tests on synthetic head outputs whose grasps are known by construction."""

import math

import numpy as np
import pytest

from graspformer_jax import geometry
from graspformer_jax.evaluation import candidates
from graspformer_jax.evaluation import decode as d
from graspformer_jax.models.head import GraspHeadOutput
from graspformer_jax.models.levels import LEVELS, STRIDES, level_stride

N_BINS = 18
ANCHOR_SCALE = 4.0
SIZE = 64  # input image side: levels of 8x8, 4x4, 2x2 cells
WIDTH = math.pi / N_BINS


class Cfg:
    anchor_scale = ANCHOR_SCALE


def logit(p):
    return math.log(p / (1 - p))


def empty_outputs(batch=1, n_classes=1):
    """All cells very unlikely (sigmoid(-20) ~ 2e-9), angle bin 9, raw box zeros."""
    out = {}
    for name, stride in zip(LEVELS, STRIDES, strict=True):
        n = SIZE // stride
        angle = np.zeros((batch, n, n, N_BINS), np.float32)
        angle[..., 9] = 5.0
        out[name] = dict(confidence=np.full((batch, n, n), -20.0, np.float32),
                         box=np.zeros((batch, n, n, 4), np.float32), angle=angle,
                         category=np.zeros((batch, n, n, n_classes), np.float32))
    return out


def put(out, level, b, row, col, *, x, y, w, h, bin_, conf, category=None):
    """Write raw values that decode (by the head's contract) to the given grasp."""
    stride = level_stride(level)
    anchor = ANCHOR_SCALE * stride
    lv = out[level]
    lv["box"][b, row, col] = [logit(x / stride - col), logit(y / stride - row),
                              math.log(w / anchor), math.log(h / anchor)]
    lv["angle"][b, row, col] = -10.0
    lv["angle"][b, row, col, bin_] = 10.0
    lv["confidence"][b, row, col] = logit(conf)
    if category is not None:
        lv["category"][b, row, col] = category


def as_head_outputs(out):
    return {k: GraspHeadOutput(**v) for k, v in out.items()}


def centre(k):
    return -math.pi / 2 + (k + 0.5) * WIDTH


def test_decodes_known_grasps_ranked_by_score():
    out = empty_outputs(batch=2)
    put(out, "s8", 0, 2, 3, x=28.0, y=20.0, w=30.0, h=12.0, bin_=4, conf=0.6)
    put(out, "s32", 0, 1, 0, x=10.0, y=40.0, w=90.0, h=20.0, bin_=15, conf=0.9)
    put(out, "s16", 1, 0, 0, x=3.0, y=5.0, w=20.0, h=8.0, bin_=0, conf=0.7)
    res = d.decode_grasps(as_head_outputs(out), Cfg, score_threshold=0.5, nms_iou=0.5,
                          refine_angle=False)
    assert [len(r) for r in res] == [2, 1]
    np.testing.assert_allclose(res[0][0], [10, 40, 90, 20, centre(15), 0, 0.9], rtol=1e-5)
    np.testing.assert_allclose(res[0][1], [28, 20, 30, 12, centre(4), 0, 0.6], rtol=1e-5)
    np.testing.assert_allclose(res[1][0], [3, 5, 20, 8, centre(0), 0, 0.7], rtol=1e-5)


def test_plain_mappings_and_head_outputs_agree():
    out = empty_outputs()
    put(out, "s8", 0, 1, 1, x=12.0, y=12.0, w=30.0, h=10.0, bin_=7, conf=0.8)
    a = d.decode_grasps(out, Cfg, score_threshold=0.5)
    b = d.decode_grasps(as_head_outputs(out), Cfg, score_threshold=0.5)
    np.testing.assert_array_equal(a[0], b[0])


def test_class_probability_multiplies_score():
    out = empty_outputs(n_classes=3)
    put(out, "s16", 0, 2, 2, x=40.0, y=40.0, w=30.0, h=10.0, bin_=9, conf=0.8,
        category=[0.0, math.log(3.0), 0.0])  # softmax -> (0.2, 0.6, 0.2)
    res = d.decode_grasps(out, Cfg, score_threshold=0.1)[0]
    assert len(res) == 1
    assert res[0, 5] == 1
    assert res[0, 6] == pytest.approx(0.8 * 0.6, rel=1e-5)


def test_threshold_top_k_and_image_size():
    out = empty_outputs()
    put(out, "s8", 0, 0, 0, x=4.0, y=4.0, w=20.0, h=8.0, bin_=0, conf=0.9)
    put(out, "s8", 0, 0, 7, x=60.0, y=4.0, w=20.0, h=8.0, bin_=0, conf=0.8)
    put(out, "s8", 0, 7, 0, x=4.0, y=60.0, w=20.0, h=8.0, bin_=0, conf=0.3)
    cands = candidates.candidate_grasps(as_head_outputs(out), ANCHOR_SCALE, top_k=5)
    assert cands["grasps"].shape == (1, 5, 5) and cands["scores"].shape == (1, 5)
    assert np.all(np.diff(np.asarray(cands["scores"][0])) <= 0)
    assert len(d.decode_grasps(out, Cfg, score_threshold=0.5)[0]) == 2
    assert len(d.decode_grasps(out, Cfg, score_threshold=0.2)[0]) == 3
    assert len(d.decode_grasps(out, Cfg, score_threshold=0.2, top_k=2)[0]) == 2
    # The valid area is 64 wide but only 48 high: the grasp centred on row 60 is padding.
    res = d.decode_grasps(out, Cfg, score_threshold=0.2, image_size=(48, 64))[0]
    np.testing.assert_allclose(res[:, 1], [4, 4])


def test_soft_argmax_refinement_by_hand():
    logits = np.full((4, N_BINS), -30.0, np.float32)
    logits[0, [5, 6]] = 2.0           # tie: argmax 5, half a bin up -> the 5/6 boundary
    logits[1, 5] = 2.0                # alone: the bin centre
    logits[2, [4, 5, 6]] = [1.0, 2.0, 0.0]
    logits[3, 17] = 2.0               # best bin 17; its right neighbour is bin 0
    logits[3, 0] = 1.0
    got = np.asarray(candidates.refine_angle_soft_argmax(logits))
    p = np.exp([1.0, 2.0, 0.0]) / np.exp([1.0, 2.0, 0.0]).sum()
    q = math.exp(1.0) / (math.exp(1.0) + math.exp(2.0))  # bins 16 at -30 contribute ~0
    expected = [centre(5) + WIDTH / 2, centre(5), centre(5) + (p[2] - p[0]) * WIDTH,
                centre(17) + q * WIDTH]
    np.testing.assert_allclose(got, expected, atol=1e-6)
    assert got[3] > math.radians(85) and got[3] < math.radians(90)


def test_refinement_wraps_at_minus_90():
    # Bins 0 and 17 tie: argmax is 0, shifted half a bin down onto -90 deg (the same as +90).
    out = empty_outputs()
    put(out, "s8", 0, 3, 3, x=28.0, y=28.0, w=30.0, h=10.0, bin_=0, conf=0.9)
    out["s8"]["angle"][0, 3, 3, 17] = 10.0
    theta = d.decode_grasps(out, Cfg, score_threshold=0.5)[0][0, 4]
    assert theta == pytest.approx(-math.pi / 2, abs=1e-6)
    assert -math.pi / 2 <= theta < math.pi / 2
    # Bin 0 slightly ahead of bin 17 pulls the angle just below bin 0's centre, not towards +85.
    out["s8"]["angle"][0, 3, 3, 17] = 9.0
    theta = d.decode_grasps(out, Cfg, score_threshold=0.5)[0][0, 4]
    q = math.exp(9.0) / (math.exp(9.0) + math.exp(10.0))
    assert theta == pytest.approx(centre(0) - q * WIDTH, abs=1e-6)


def test_rotated_nms_by_hand():
    grasps = np.array([[50, 50, 40, 10, 0],
                       [52, 50, 40, 10, 0],             # IoU 38/42 with the first: dropped
                       [50, 50, 40, 10, math.pi / 2],   # crossing: IoU 100/700 = 1/7, kept
                       [150, 50, 40, 10, 0]], float)    # far away: kept
    scores = np.array([0.9, 0.95, 0.8, 0.1])
    keep = d.rotated_nms(grasps, scores, 0.5)
    np.testing.assert_array_equal(keep, [1, 2, 3])
    # At 0.1 the crossing one (IoU 1/7 with grasp 1 too) goes as well.
    np.testing.assert_array_equal(d.rotated_nms(grasps, scores, 0.1), [1, 3])
    assert len(d.rotated_nms(grasps, scores, 1.0)) == 4


def greedy_nms_reference(grasps, scores, threshold, classes=None):
    """The textbook greedy NMS over shapely's full IoU matrix, as a reference."""
    import shapely

    order = np.argsort(-np.asarray(scores), kind="stable")
    polys = shapely.polygons(geometry.grasps_to_rectangles(grasps[order]))
    inter = shapely.area(shapely.intersection(polys[:, None], polys[None, :]))
    area = shapely.area(polys)
    ious = inter / (area[:, None] + area[None, :] - inter)
    if classes is not None:
        ious = np.where(classes[order][:, None] == classes[order][None, :], ious, 0.0)
    dropped, keep = np.zeros(len(order), bool), []
    for i in range(len(order)):
        if not dropped[i]:
            keep.append(i)
            dropped |= ious[i] > threshold
    return order[keep]


@pytest.mark.parametrize("threshold", [0.0, 0.3, 0.5, 0.8])
def test_rotated_nms_matches_the_full_matrix_greedy_reference(threshold):
    """Clustered candidates like a detector's (100 around three objects, 3 classes, tied
    scores included): the same kept indices in the same order as greedy NMS over shapely's
    full matrix, per class or not, and ``max_keep`` gives that list's first entries."""
    rng = np.random.default_rng(int(threshold * 10))
    centres = rng.uniform(20, 200, (3, 2))[rng.integers(0, 3, 100)]
    g = np.column_stack([centres + rng.normal(0, 6, (100, 2)), rng.uniform(15, 40, 100),
                         rng.uniform(5, 15, 100), rng.uniform(-math.pi / 2, math.pi / 2, 100)])
    scores = np.round(rng.uniform(0, 1, 100), 2)  # ties: the stable order decides
    classes = rng.integers(0, 3, 100)
    for cls in (None, classes):
        want = greedy_nms_reference(g, scores, threshold, cls)
        np.testing.assert_array_equal(d.rotated_nms(g, scores, threshold, cls), want)
        for cap in (1, 7, 500):
            np.testing.assert_array_equal(d.rotated_nms(g, scores, threshold, cls, max_keep=cap),
                                          want[:cap])


def test_greedy_keep_by_hand():
    """Rank 1 drops 3, but rank 0 dropped rank 1 first, so 3 stays; 0 drops 2."""
    np.testing.assert_array_equal(d.greedy_keep(4, [0, 1, 0], [1, 3, 2]), [0, 3])
    np.testing.assert_array_equal(d.greedy_keep(4, [], []), [0, 1, 2, 3])
    np.testing.assert_array_equal(d.greedy_keep(4, [], [], max_keep=2), [0, 1])


def test_select_grasps_stops_nms_at_max_grasps_only_when_nothing_reranks():
    """Without rank decay or a per-class cap the first max_grasps that NMS keeps are the
    answer; with rank decay the later ones still compete, as without the stop."""
    rng = np.random.default_rng(3)
    g = np.column_stack([rng.uniform(0, 60, (40, 2)), rng.uniform(10, 20, (40, 2)),
                         rng.uniform(-1.5, 1.5, 40)])
    s, c = rng.uniform(0, 1, 40), rng.integers(0, 2, 40)
    full = d.select_grasps(g, c, s, max_grasps=None)
    np.testing.assert_array_equal(d.select_grasps(g, c, s, max_grasps=5), full[:5])
    decayed = d.rerank_rows(d.select_grasps(g, c, s, max_grasps=None), rank_decay=0.5,
                            max_grasps=5)
    np.testing.assert_array_equal(d.select_grasps(g, c, s, max_grasps=5, rank_decay=0.5),
                                  decayed)


def test_nms_iou_threshold_on_crossing_pair():
    # IoU 1/7 = 0.143: the pair survives at 0.15 but not at 0.14.
    pair = np.array([[50, 50, 40, 10, 0], [50, 50, 40, 10, math.pi / 2]], float)
    assert list(d.rotated_nms(pair, [0.9, 0.8], 0.15)) == [0, 1]
    assert list(d.rotated_nms(pair, [0.9, 0.8], 0.14)) == [0]


def test_nms_is_class_aware():
    g = np.array([[50, 50, 40, 10, 0], [51, 50, 40, 10, 0]], float)
    rows = d.select_grasps(g, [0, 1], [0.9, 0.8], nms_iou=0.5)
    assert len(rows) == 2
    assert len(d.select_grasps(g, [0, 1], [0.9, 0.8], nms_iou=0.5, class_aware=False)) == 1
    assert len(d.select_grasps(g, [1, 1], [0.9, 0.8], nms_iou=0.5)) == 1


def test_records_and_to_original():
    rows = np.array([[111.5, 111.5, 56.0, 28.0, math.radians(30), 2, 0.87654]])
    # Crop (80, 0, 448) of a 608x448 image resized to 224: scale 2, shift 80 in x.
    back = d.to_original(rows, (80, 0, 448), 224)
    np.testing.assert_allclose(back[0, :4], [(111.5 + 0.5) * 2 - 0.5 + 80,
                                             (111.5 + 0.5) * 2 - 0.5, 112, 56])
    assert back[0, 4] == pytest.approx(math.radians(30))
    rec = d.grasp_records(back, class_names=["a", "b", "c"])[0]
    assert rec["theta_deg"] == pytest.approx(30.0) and rec["class"] == 2
    assert rec["class_name"] == "c" and rec["score"] == pytest.approx(0.8765)
    assert d.grasp_records(np.zeros((0, 7))) == []


def test_missing_level_is_a_clear_error():
    out = empty_outputs()
    del out["s16"]
    with pytest.raises(ValueError, match="lack levels"):
        d.decode_grasps(out, Cfg)


def test_score_heatmap_takes_the_max_over_levels():
    out = empty_outputs()
    put(out, "s32", 0, 1, 0, x=10.0, y=40.0, w=90.0, h=20.0, bin_=0, conf=0.9)
    put(out, "s8", 0, 2, 3, x=28.0, y=20.0, w=30.0, h=12.0, bin_=0, conf=0.6)
    put(out, "s8", 0, 5, 1, x=12.0, y=44.0, w=30.0, h=12.0, bin_=0, conf=0.95)
    hm = np.asarray(candidates.score_heatmap(as_head_outputs(out)))[0]
    expected = np.full((8, 8), 1 / (1 + math.exp(20.0)))
    expected[4:8, 0:4] = 0.9  # the s32 cell (1, 0) covers s8 rows 4..7, columns 0..3
    expected[2, 3] = 0.6
    expected[5, 1] = 0.95
    np.testing.assert_allclose(hm, expected, rtol=1e-5)
    both = candidates.device_outputs(as_head_outputs(out), ANCHOR_SCALE, top_k=3)
    assert set(both) == {"grasps", "classes", "scores", "heatmap"}
    np.testing.assert_allclose(np.asarray(both["scores"][0]), [0.95, 0.9, 0.6], rtol=1e-5)


def test_box_voting_by_hand():
    """vote_iou: a kept grasp becomes the score-weighted mean of the candidates overlapping it
    by IoU > vote_iou (itself included); the score and the ranking stay; candidates of
    another class vote only without class-aware NMS."""
    g = np.array([[50, 50, 40, 10, 0],      # kept (0.9)
                  [52, 50, 40, 10, 0],      # IoU 38/42 with it: suppressed, votes
                  [50, 51, 40, 10, 0],      # IoU 9/11, another class
                  [150, 50, 40, 12, 0]],    # far away: kept, alone
                 float)
    scores, classes = np.array([0.9, 0.3, 0.6, 0.5]), np.array([0, 0, 1, 0])
    plain = d.select_grasps(g, classes, scores, nms_iou=0.5)
    voted = d.select_grasps(g, classes, scores, nms_iou=0.5, vote_iou=0.5)
    np.testing.assert_array_equal(voted[:, 5:], plain[:, 5:])
    np.testing.assert_allclose(voted[0, :5], [(0.9 * 50 + 0.3 * 52) / 1.2, 50, 40, 10, 0])
    np.testing.assert_allclose(voted[1:, :5], plain[1:, :5])  # the class-1 grasp and the far one
    agnostic = d.select_grasps(g, classes, scores, nms_iou=0.5, vote_iou=0.5, class_aware=False)
    np.testing.assert_allclose(agnostic[0, :2], [(0.9 * 50 + 0.3 * 52 + 0.6 * 50) / 1.8,
                                                 (0.9 * 50 + 0.3 * 50 + 0.6 * 51) / 1.8])
    # Above 38/42 = 0.905 only the kept grasp itself votes.
    np.testing.assert_allclose(d.select_grasps(g, classes, scores, vote_iou=0.95), plain)
    with pytest.raises(ValueError, match="vote_iou must be in"):
        d.vote_boxes(g[:1], [0], g, scores, classes, 1.0)
