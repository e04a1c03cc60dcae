"""The README's Python model example runs as written: the snippet is read from README.md and
executed with the tiny ``swin_test`` model at 64 px, on the embedded Cornell image it names."""

import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"
FULL_SIZE = 'detector_config("swin_cpu"), 224'
TINY = 'detector_config("swin_test"), 64'


def model_snippet() -> str:
    """The README's one ```python block that decodes grasps."""
    blocks = re.findall(r"^```python\n(.*?)^```$", README.read_text(), re.S | re.M)
    found = [b for b in blocks if "decode_grasps" in b]
    assert len(found) == 1, f"expected one Python block with decode_grasps, found {len(found)}"
    return found[0]


def test_readme_model_snippet_runs_and_maps_grasps_to_source_pixels(capsys):
    code = model_snippet()
    assert code.count(FULL_SIZE) == 1  # the one line the test shrinks
    namespace = {}
    exec(compile(code.replace(FULL_SIZE, TINY), str(README), "exec"), namespace)

    grasps, in_source = namespace["grasps"], namespace["in_source"]
    assert namespace["source"].shape == (480, 640, 3)
    assert namespace["images"].shape == (1, 64, 64, 3)
    assert 1 <= len(grasps) <= 5 and grasps.shape[1] == 7 and np.all(np.isfinite(grasps))
    # By hand: the 360 px crop at (140, 60) was resized to 64 px, so a pixel is 360/64 source
    # pixels, with pixel centres mapped to pixel centres (as cv2.resize does): x + 0.5 scales.
    # Angles, classes and scores are unchanged.
    scale = 360 / 64
    np.testing.assert_allclose(in_source[:, 0], 140 + scale * (grasps[:, 0] + 0.5) - 0.5,
                               atol=1e-6)
    np.testing.assert_allclose(in_source[:, 1], 60 + scale * (grasps[:, 1] + 0.5) - 0.5,
                               atol=1e-6)
    np.testing.assert_allclose(in_source[:, 2:4], scale * grasps[:, 2:4], atol=1e-6)
    np.testing.assert_allclose(in_source[:, 4:], grasps[:, 4:], atol=1e-9)
    assert np.all(np.diff(grasps[:, 6]) <= 0)  # ranked by score
    assert f"'x': {round(float(in_source[0, 0]), 2)}," in capsys.readouterr().out
