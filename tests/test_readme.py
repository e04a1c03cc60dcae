"""The README as a user reads it: its commands and its Python snippet run, its links resolve,
it stays a guide (short, no lab-notebook detail), and the docs a user reads carry no commit
hashes, clock times or internal work-item numbers.

The quick start's training command in a fresh directory, and the snippet's trained-parameters
alternative on that run, are the slow end-to-end tests of ``tests/test_end_to_end.py`` (not
trained a second time here); this module checks that the README's commands are exactly what
that test and CI (``.ci/run``) run."""

import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
FULL_SIZE = 'detector_config("swin_cpu"), 224, None'
TINY = 'detector_config("swin_test"), 64, None'
TRAINED = '# cfg, params = load_for_inference("runs/default")'
MAX_README_LINES = 250
USER_DOCS = [README, *sorted((ROOT / "docs").glob("*.md"))]  # docs/lab/ is the notebook
ALL_DOCS = [*USER_DOCS, *sorted((ROOT / "docs" / "lab").glob("*.md"))]


def fenced_blocks(language: str) -> list[str]:
    return re.findall(rf"^```{language}\n(.*?)^```$", README.read_text(), re.S | re.M)


def model_snippet() -> str:
    """The README's one ```python block that decodes grasps."""
    found = [b for b in fenced_blocks("python") if "decode_grasps" in b]
    assert len(found) == 1, f"expected one Python block with decode_grasps, found {len(found)}"
    return found[0]


def run_snippet(code: str) -> dict:
    namespace = {}
    exec(compile(code, str(README), "exec"), namespace)
    return namespace


def check_source_mapping(grasps, in_source, size):
    # By hand: the 360 px crop at (140, 60) was resized to `size` px, so a pixel is 360/size
    # source pixels, with pixel centres mapped to pixel centres (as cv2.resize does): x + 0.5
    # scales. Angles, classes and scores are unchanged.
    scale = 360 / size
    np.testing.assert_allclose(in_source[:, 0], 140 + scale * (grasps[:, 0] + 0.5) - 0.5,
                               atol=1e-6)
    np.testing.assert_allclose(in_source[:, 1], 60 + scale * (grasps[:, 1] + 0.5) - 0.5,
                               atol=1e-6)
    np.testing.assert_allclose(in_source[:, 2:4], scale * grasps[:, 2:4], atol=1e-6)
    np.testing.assert_allclose(in_source[:, 4:], grasps[:, 4:], atol=1e-9)


def test_readme_model_snippet_runs_and_maps_grasps_to_source_pixels(capsys):
    code = model_snippet()
    assert code.count(FULL_SIZE) == 1  # the one line the test shrinks
    namespace = run_snippet(code.replace(FULL_SIZE, TINY))
    grasps, in_source = namespace["grasps"], namespace["in_source"]
    assert namespace["source"].shape == (480, 640, 3)
    assert namespace["images"].shape == (1, 64, 64, 3)
    assert 1 <= len(grasps) <= 5 and grasps.shape[1] == 7 and np.all(np.isfinite(grasps))
    check_source_mapping(grasps, in_source, 64)
    assert np.all(np.diff(grasps[:, 6]) <= 0)  # ranked by score
    assert f"'x': {round(float(in_source[0, 0]), 2)}," in capsys.readouterr().out


def test_quick_start_is_the_two_commands_ci_and_the_end_to_end_test_run():
    (block,) = [b for b in fenced_blocks("bash") if "pytest" in b and "experiments.train" in b]
    commands = [line.split("#", 1)[0].strip() for line in block.strip().splitlines()]
    assert commands == ["pip install -e '.[dev]' && python -m experiments.train",
                        "pip install -e '.[dev]' && python -m pytest -q"]
    ci = (ROOT / ".ci" / "run").read_text()
    assert "pip install -q --no-compile -e '.[dev]'" in ci
    assert ci.strip().endswith("python -m pytest -q")
    e2e = (ROOT / "tests" / "test_end_to_end.py").read_text()
    # quick_start runs the module with no argument, in a fresh directory (the module fixture's)
    assert '[sys.executable, "-m", "experiments.train"], cwd=cwd,' in e2e
    assert 'cwd = tmp_path_factory.mktemp("fresh")\n    return quick_start(cwd), cwd' in e2e


def test_quick_start_output_has_the_lines_the_run_prints():
    (shown,) = [b for b in fenced_blocks("") if "done: " in b]
    assert re.search(r"^step \d+/\d+ \(\d+%\) ep \d+ \| loss\(weighted\) [0-9.]+ \| "
                     r"terms\(unweighted\) box .* img/s", shown, re.M)
    assert re.search(r"^val step \d+: accuracy [0-9.]+ ", shown, re.M)
    assert re.search(r"^done: \d+ steps .* val accuracy [0-9.]+ \(top-1, 4 images; best .*\); "
                     r"checkpoint runs/default/checkpoints/\d+$", shown, re.M)


def test_readme_is_a_guide_not_a_notebook():
    lines = README.read_text().splitlines()
    assert len(lines) <= MAX_README_LINES, f"README.md has {len(lines)} lines"


def slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    text = heading.strip().lower().replace("`", "")
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    text = re.sub(r"^```.*?^```$", "", path.read_text(), flags=re.S | re.M)
    return {slug(h) for h in re.findall(r"^#{1,6} (.+)$", text, re.M)}


@pytest.mark.parametrize("doc", ALL_DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(doc):
    text = re.sub(r"^```.*?^```$", "", doc.read_text(), flags=re.S | re.M)
    broken = []
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:", target):
            continue  # http(s), mailto
        path, _, anchor = target.partition("#")
        where = (doc.parent / path).resolve() if path else doc
        if not where.exists():
            broken.append(target)
        elif anchor and where.suffix == ".md" and anchor not in anchors(where):
            broken.append(f"{target} (no such heading)")
    assert not broken, f"{doc.relative_to(ROOT)}: broken links {broken}"


NOTEBOOK_DETAIL = {
    "commit hash": r"\b(?:commit|tree|clones? of|at) [0-9a-f]{7,40}\b",
    "clock time": r"\b\d{1,2}:\d{2} UTC\b",
    "work-item number": r"\bissue \d+\b",
}


@pytest.mark.parametrize("doc", USER_DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_user_docs_carry_no_notebook_detail(doc):
    text = doc.read_text()
    found = {what: re.findall(pattern, text, re.I) for what, pattern in NOTEBOOK_DETAIL.items()}
    assert not any(found.values()), f"{doc.relative_to(ROOT)}: {found} (belongs in docs/lab/)"


def test_the_readme_says_each_shipped_models_limits_as_its_record_does():
    """The sentence each shipped model's record.json carries as ``limits`` (written by the
    export, and printed in predict's and serve's model banner) is in the README too."""
    import json

    from graspformer_jax.inference.shipped import MODELS_DIR, SHIPPED

    text = " ".join(README.read_text().split())
    for name in SHIPPED:
        record = json.loads((MODELS_DIR / name / "record.json").read_text())
        limits = " ".join(str(record.get("limits") or "").split())
        assert limits and limits in text, f"{name}: the README does not say {limits!r}"


def test_the_readme_picture_is_what_its_script_draws_now(tmp_path):
    """``docs/img/make_predict_example.py`` makes the README's picture (predict --viz of the
    shipped model, as a user runs it); the committed picture is its output, not an older
    drawing. Regenerate it with ``python docs/img/make_predict_example.py``."""
    import importlib.util

    import cv2

    script = ROOT / "docs" / "img" / "make_predict_example.py"
    assert "docs/img/predict_example.png" in README.read_text() and script.is_file()
    spec = importlib.util.spec_from_file_location("make_predict_example", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    made = tmp_path / "example.png"
    assert module.main(["--out", str(made)]) == 0
    got = cv2.imread(str(made))
    committed = cv2.imread(str(ROOT / "docs" / "img" / "predict_example.png"))
    assert got is not None and committed is not None and got.shape == committed.shape
    # the same picture, up to the last bits of another machine's floating point
    assert np.abs(got.astype(int) - committed.astype(int)).mean() < 1.0
