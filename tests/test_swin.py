"""Swin encoder: bias index and shifted-window mask against brute force, mask by perturbation,
shapes (square and non-square), stage selection and the Swin-T parameter count."""

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from graspformer_jax.configs import SwinConfig, swin_config
from graspformer_jax.models.detector import count_params
from graspformer_jax.models.swin import (
    SwinEncoder,
    WindowAttention,
    relative_position_index,
    shifted_window_mask,
    window_geometry,
    window_partition,
)


@pytest.mark.parametrize("window", [(7, 7), (2, 2), (7, 3)])
def test_relative_position_index_brute_force(window):
    t = 7
    idx = relative_position_index(window, t)
    coords = [(r, c) for r in range(window[0]) for c in range(window[1])]  # row-major tokens
    for i, (ri, ci) in enumerate(coords):
        for j, (rj, cj) in enumerate(coords):
            # flat index of the offset (dr, dc) in a (2t-1) x (2t-1) table
            assert idx[i, j] == (ri - rj + t - 1) * (2 * t - 1) + (ci - cj + t - 1)
    if window == (7, 7):  # the official table: every offset appears, the centre on the diagonal
        assert set(np.unique(idx)) == set(range(13 * 13))
        assert (np.diag(idx) == 6 * 13 + 6).all()


def _shifted_origins(length: int, shift: int) -> np.ndarray:
    """Original coordinate of each position of a map rolled by -shift."""
    return (np.arange(length) + shift) % length


@pytest.mark.parametrize("padded,window,shift", [((14, 14), (7, 7), (3, 3)),
                                                 ((14, 21), (7, 7), (3, 3)),
                                                 ((7, 14), (7, 7), (0, 3))])
def test_mask_matches_brute_force_adjacency(padded, window, shift):
    """Two tokens of a shifted window may attend iff the roll did not wrap between them on
    either axis (their distance in the original map equals their distance in the window)."""
    mask = shifted_window_mask(padded, window, shift)
    hp, wp = padded
    orig_r, orig_c = _shifted_origins(hp, shift[0]), _shifted_origins(wp, shift[1])
    nwr, nwc = hp // window[0], wp // window[1]
    assert mask.shape == (nwr * nwc, window[0] * window[1], window[0] * window[1])
    for k, (a, b) in enumerate(itertools.product(range(nwr), range(nwc))):
        pos = [(a * window[0] + r, b * window[1] + c)
               for r in range(window[0]) for c in range(window[1])]
        for i, (pi, qi) in enumerate(pos):
            for j, (pj, qj) in enumerate(pos):
                same = (abs(orig_r[pi] - orig_r[pj]) == abs(pi - pj)
                        and abs(orig_c[qi] - orig_c[qj]) == abs(qi - qj))
                assert mask[k, i, j] == (0.0 if same else -100.0)
    assert shifted_window_mask(padded, window, (0, 0)) is None


def test_mask_blocks_information_between_regions():
    """Perturb one token; tokens of other regions of the same window must not change."""
    padded, window, shift = (14, 14), (7, 7), (3, 3)
    mask = shifted_window_mask(padded, window, shift)
    attn = WindowAttention(dim=8, num_heads=2, window_size=7)
    x = jax.random.normal(jax.random.key(0), (1, 14, 14, 8))
    params = jax.jit(lambda k, w: attn.init(k, w, window, mask))(jax.random.key(1),
                                                                 window_partition(x, window))
    # make the bias table matter
    params = jax.tree_util.tree_map(lambda p: p * 50.0 if p.shape == (169, 2) else p, params)

    @jax.jit
    def run(x):
        return attn.apply(params, window_partition(x, window), window, mask)

    base = run(x)
    k, token = 3, 0  # the last window (both axes wrapped): 4 regions
    r, c = divmod(token, 7)
    x2 = x.at[0, 7 + r, 7 + c].add(10.0)
    diff = np.abs(np.asarray(run(x2) - base)).max(axis=-1)  # (nW, N)
    same_region = mask[k, token] == 0.0
    assert (diff[k][~same_region] == 0.0).all(), "information leaked across shifted regions"
    assert (diff[k][same_region] > 1e-4).all()
    other = np.ones(4, bool)
    other[k] = False
    assert (diff[other] == 0.0).all()  # other windows untouched
    assert 0 < same_region.sum() < 49


def test_window_geometry_rules():
    assert window_geometry(56, 56, 7, 3) == ((7, 7), (3, 3), (56, 56))
    assert window_geometry(8, 10, 7, 3) == ((7, 7), (3, 3), (14, 14))  # pad right/bottom
    assert window_geometry(7, 10, 7, 3) == ((7, 7), (0, 3), (7, 14))  # map <= window on rows
    assert window_geometry(2, 2, 7, 3) == ((2, 2), (0, 0), (2, 2))  # window shrinks to the map


@pytest.mark.parametrize("hw", [(224, 224), (256, 320)])
def test_encoder_shapes(hw):
    cfg = swin_config("swin_test", out_indices=(0, 1, 2, 3))
    enc = SwinEncoder(cfg)
    x = jnp.zeros((2,) + hw + (3,))
    variables = jax.eval_shape(enc.init, jax.random.key(0), x)
    out = jax.eval_shape(enc.apply, variables, x)
    h, w = hw
    assert set(out) == {"s4", "s8", "s16", "s32"}
    for i, (key, stride) in enumerate((("s4", 4), ("s8", 8), ("s16", 16), ("s32", 32))):
        assert out[key].shape == (2, h // stride, w // stride, 16 * 2**i)


def test_stages_selectable():
    cfg = swin_config("swin_test", out_indices=(1, 2))
    enc = SwinEncoder(cfg)
    x = jnp.zeros((1, 64, 96, 3))
    variables = jax.eval_shape(enc.init, jax.random.key(0), x)
    out = jax.eval_shape(enc.apply, variables, x)
    assert set(out) == {"s8", "s16"}
    params = variables["params"]
    assert "layers_3" not in params and "norm0" not in params and "norm1" in params
    assert "downsample" not in params["layers_2"]  # no merging after the last used stage
    with pytest.raises(ValueError, match="out_indices"):
        SwinConfig(out_indices=(4,))


def test_swin_t_parameter_count():
    """Official Swin-T: 28.29 M with its 0.77 M ImageNet head -> 27.5 M encoder."""
    enc = SwinEncoder(swin_config("swin_t"))
    variables = jax.eval_shape(enc.init, jax.random.key(0), jnp.zeros((1, 224, 224, 3)))
    n = count_params(variables["params"])
    assert abs(n - 27.5e6) / 27.5e6 < 0.005, n
    # exact: official 28,288,354 - head 769,000 - final norm 1,536 + output norms 1..3 2,688
    assert n == 28_288_354 - 769_000 - 1_536 + 2 * (192 + 384 + 768)


def test_official_window_rule_geometry():
    # the smaller side decides, for both axes; timm decides per axis
    assert window_geometry(7, 14, 7, 3, "official") == ((7, 7), (0, 0), (7, 14))
    assert window_geometry(7, 14, 7, 3, "timm") == ((7, 7), (0, 3), (7, 14))
    assert window_geometry(5, 12, 7, 3, "official") == ((5, 5), (0, 0), (5, 15))
    assert window_geometry(5, 12, 7, 3, "timm") == ((5, 7), (0, 3), (5, 14))
    assert window_geometry(14, 28, 7, 3, "official") == window_geometry(14, 28, 7, 3, "timm")
    with pytest.raises(ValueError, match="window_rule"):
        SwinConfig(window_rule="detection")


def _one_block(rule: str):
    from graspformer_jax.models.swin import SwinBlock

    block = SwinBlock(dim=16, num_heads=2, window_size=7, shift=3, window_rule=rule)
    x = jax.random.normal(jax.random.key(0), (1, 7, 14, 16))
    params = jax.jit(block.init)(jax.random.key(1), x)
    params = jax.tree_util.tree_map(lambda p: p * 20.0 if p.shape == (169, 2) else p, params)
    return jax.jit(lambda x: block.apply(params, x)), x


@pytest.mark.parametrize("rule", ["official", "timm"])
def test_window_rule_on_a_7x14_map(rule):
    """Official rule: 7x14 map, window 7 -> two unshifted 7x7 windows, so the left window's
    output cannot depend on the right half. timm's rule shifts the columns: it does."""
    run, x = _one_block(rule)
    base = np.asarray(run(x))
    noise = jax.random.normal(jax.random.key(2), (1, 7, 7, 16))  # not a per-token constant,
    moved = np.asarray(run(x.at[:, :, 7:].add(noise)))  # which LayerNorm would remove
    left_change = np.abs(moved[:, :, :7] - base[:, :, :7]).max()
    if rule == "official":
        assert left_change == 0.0
    else:
        assert left_change > 1e-3


def test_window_rules_differ_only_in_the_last_stage_at_224x448():
    cfg = swin_config("swin_test", out_indices=(0, 1, 2, 3))
    x = jax.random.normal(jax.random.key(3), (1, 224, 448, 3))
    params = jax.jit(SwinEncoder(cfg).init)(jax.random.key(4), x[:, :64, :64])  # any size
    params = jax.tree_util.tree_map(lambda p: p * 20.0 if p.shape[:1] == (169,) else p, params)

    def run(rule):
        model = SwinEncoder(dataclasses.replace(cfg, window_rule=rule))
        return jax.jit(model.apply)(params, x)

    timm, official = run("timm"), run("official")
    for key in ("s4", "s8", "s16"):  # maps 56x112, 28x56, 14x28: larger than the window
        np.testing.assert_array_equal(np.asarray(timm[key]), np.asarray(official[key]))
    a, b = np.asarray(timm["s32"]), np.asarray(official["s32"])  # 7x14: the rules differ
    assert a.shape == b.shape == (1, 7, 14, 128)
    assert np.abs(a - b).max() / np.abs(a).max() > 1e-3
