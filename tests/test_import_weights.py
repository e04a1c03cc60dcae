"""Importer: parity with the timm reference fixture (square and non-square), both checkpoint
layouts, file formats, merging into the detector, and clear errors."""

import json
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import import_swin
from graspformer_jax.configs import SwinConfig, detector_config
from graspformer_jax.models.detector import GraspDetector
from graspformer_jax.models.import_weights import (
    WeightImportError,
    convert_state_dict,
    detect_layout,
    load_encoder_params,
    merge_encoder_params,
    read_state_dict,
    unflatten,
)
from graspformer_jax.models.swin import SwinEncoder

FIXTURE = Path(__file__).parent / "fixtures" / "swin_parity.npz"


@pytest.fixture(scope="module")
def fixture():
    with np.load(FIXTURE) as z:
        data = {k: z[k] for k in z.files}
    meta = json.loads(str(data.pop("config")))
    state = {k[len("state/"):]: v for k, v in data.items() if k.startswith("state/")}
    config = SwinConfig(embed_dim=meta["embed_dim"], depths=tuple(meta["depths"]),
                        num_heads=tuple(meta["num_heads"]), window_size=meta["window_size"],
                        mlp_ratio=meta["mlp_ratio"], drop_path_rate=0.0,
                        out_indices=(0, 1, 2, 3))
    return state, config, data


def _to_official(state):
    """timm layout -> microsoft layout: layers.{i}.downsample -> layers.{i-1}.downsample."""
    def rename(k):
        m = re.match(r"layers\.(\d+)\.downsample\.(.*)", k)
        return f"layers.{int(m.group(1)) - 1}.downsample.{m.group(2)}" if m else k
    return {rename(k): v for k, v in state.items()}


@pytest.mark.parametrize("tag", ["224x224", "256x320", "224x320"])
def test_parity_with_reference(fixture, tag):
    state, config, data = fixture
    params, report = convert_state_dict(state, config)
    assert report["layout"] == "timm" and report["fresh"] == []
    pixels = data[f"input_{tag}"]
    x = (pixels.astype(np.float32) - 127.5) / 64.0
    with jax.default_matmul_precision("highest"):
        out = jax.jit(SwinEncoder(config).apply)({"params": unflatten(params)}, x)
    for stride in (4, 8, 16, 32):
        want = data[f"out_{tag}_s{stride}"]
        got = np.asarray(out[f"s{stride}"])
        assert got.shape == want.shape
        rel = np.abs(got - want).max() / np.abs(want).max()
        print(f"{tag} s{stride}: max relative error {rel:.2e}")
        assert rel <= 1e-5, f"{tag} stride {stride}: relative error {rel:.2e}"


def test_official_layout_gives_the_same_params(fixture):
    state, config, _ = fixture
    official = _to_official(state)
    assert detect_layout(official) == "official" and detect_layout(state) == "timm"
    a, _ = convert_state_dict(state, config)
    b, report = convert_state_dict(official, config)
    assert report["layout"] == "official" and a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    # the importer's transposes: Linear (out, in) -> (in, out), Conv2d OIHW -> HWIO
    np.testing.assert_array_equal(a["layers_0/blocks_1/attn/qkv/kernel"],
                                  state["layers.0.blocks.1.attn.qkv.weight"].T)
    np.testing.assert_array_equal(a["patch_embed/proj/kernel"],
                                  state["patch_embed.proj.weight"].transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(a["layers_0/downsample/reduction/kernel"],
                                  state["layers.1.downsample.reduction.weight"].T)


def test_skipped_and_fresh(fixture):
    state, config, _ = fixture
    # what official classification checkpoints carry besides the encoder weights
    extra = {"head.fc.weight": np.zeros((5, 96)), "head.fc.bias": np.zeros(5),
             "norm.weight": np.ones(96), "norm.bias": np.zeros(96),
             "layers.0.blocks.0.attn.relative_position_index": np.zeros((49, 49)),
             "layers.0.blocks.1.attn_mask": np.zeros((64, 49, 49))}
    state = dict(state, **extra)
    no_out_norms = {k: v for k, v in state.items() if not re.match(r"norm\d\.", k)}
    params, report = convert_state_dict(no_out_norms, config)
    assert sorted(report["fresh"]) == sorted(f"norm{i}/{p}" for i in range(4)
                                             for p in ("bias", "scale"))
    assert not any(k.startswith("norm") for k in params)
    skipped = report["skipped"]
    assert set(extra) == set(skipped)


def test_errors_are_clear(fixture, tmp_path):
    state, config, _ = fixture
    broken = {k: v for k, v in state.items() if k != "layers.2.blocks.1.attn.qkv.weight"}
    with pytest.raises(WeightImportError, match=r"missing.*layers\.2\.blocks\.1\.attn\.qkv\.w"):
        convert_state_dict(broken, config, where="ckpt.npz")
    bad = dict(state)
    bad["layers.1.blocks.0.mlp.fc1.weight"] = bad["layers.1.blocks.0.mlp.fc1.weight"].T
    with pytest.raises(WeightImportError, match=r"shape mismatch.*layers\.1\.blocks\.0\.mlp\.fc1"):
        convert_state_dict(bad, config)
    bigger = dict(state, **{"layers.3.blocks.2.norm1.weight": np.ones(96)})
    with pytest.raises(WeightImportError, match=r"no place.*layers\.3\.blocks\.2"):
        convert_state_dict(bigger, config)
    with pytest.raises(WeightImportError, match="no such checkpoint"):
        read_state_dict(tmp_path / "nope.npz")
    (tmp_path / "w.h5").write_bytes(b"")
    with pytest.raises(WeightImportError, match="unknown checkpoint type"):
        read_state_dict(tmp_path / "w.h5")
    try:
        import torch  # noqa: F401
    except ImportError:
        (tmp_path / "w.pth").write_bytes(b"")
        with pytest.raises(WeightImportError, match="needs torch"):
            read_state_dict(tmp_path / "w.pth")


def test_cli_roundtrip_and_merge(fixture, tmp_path, capsys):
    from safetensors.numpy import save_file

    state, config, _ = fixture
    src = tmp_path / "swin.safetensors"
    save_file({f"backbone.{k}": v for k, v in _to_official(state).items()}, str(src))
    cfg = detector_config("swin_test", encoder=SwinConfig(
        embed_dim=config.embed_dim, depths=config.depths, num_heads=config.num_heads))
    out_dir = tmp_path / "imported"
    rc = import_swin.main(["--src", str(src), "--config", "swin_test", "--out", str(out_dir)])
    assert rc == 2 and "shape mismatch" in capsys.readouterr().err  # C=16 config vs C=12 ckpt
    from graspformer_jax.configs import model as model_configs

    model_configs.SWIN_CONFIGS["fixture_tiny"] = cfg.encoder
    try:
        rc = import_swin.main(["--src", str(src), "--config", "fixture_tiny", "--out",
                               str(out_dir)])
    finally:
        del model_configs.SWIN_CONFIGS["fixture_tiny"]
    printed = capsys.readouterr().out
    assert rc == 0 and "official layout" in printed and "loaded" in printed
    assert "skipped" in printed and "norm0.weight" in printed  # stage 0 output is not used
    encoder = load_encoder_params(out_dir)
    model = GraspDetector(cfg)
    shapes = jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, 64, 64, 3), jnp.uint8))
    variables = jax.tree_util.tree_map(lambda s: np.full(s.shape, 0.5, s.dtype), shapes)
    merged = merge_encoder_params(variables["params"], encoder)
    np.testing.assert_array_equal(merged["encoder"]["layers_1"]["blocks_0"]["attn"]["qkv"]["bias"],
                                  state["layers.1.blocks.0.attn.qkv.bias"])
    np.testing.assert_array_equal(merged["encoder"]["norm2"]["scale"], state["norm2.weight"])
    assert merged["decoder"] is variables["params"]["decoder"]
    assert merged["encoder"]["norm3"]["bias"].shape == (96,)
    assert jax.tree_util.tree_structure(merged) == jax.tree_util.tree_structure(
        variables["params"])
    with pytest.raises(WeightImportError, match="not in the model"):
        merge_encoder_params(variables["params"], {"layers_9": {"x": np.zeros(1)}})
