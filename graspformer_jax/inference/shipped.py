"""The trained models shipped inside the package, and the record each one carries.

A shipped model is an exported bundle (``predictor.py`` describes its files) in
``graspformer_jax/assets/models/<name>/`` plus ``record.json``::

    name            "cornell"
    recipe          the training recipe ("cornell_jacquard_cpu")
    training_data   {"description", "n_images", "source_ids"}: the images that trained it
    limits          what a user must know of where it works (what it saw; what does not carry
                    over), printed in predict's and serve's model line and GET /model
    reproduce       {"run", "train", "export", "commit", "export_commit", "checkpoint"}: how
                    to train and export it again; paths are relative (the run folder is
                    ``run``, as the training command writes it), none of the exporting machine
                    ("previous_export": the export of the bundle it was exported again from)
    accuracy        {"text", "source"}: its measured accuracy and the report that measured it
    categories      the category names (None: one class)
    image_size      the model's input side in pixels

``inference.load("cornell")`` opens one by name as well as by path. This module needs only
the standard library.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

MODELS_DIR = Path(__file__).resolve().parents[1] / "assets" / "models"
#: The models the package ships; ``DEFAULT_MODEL`` is what ``experiments.predict`` and
#: ``experiments.eval`` use without ``--checkpoint``.
SHIPPED = ("cornell", "scenes")
DEFAULT_MODEL = "cornell"
RECORD_FILE = "record.json"
_NAME = re.compile(r"^[a-z0-9][a-z0-9_-]*$")


def is_model_name(text) -> bool:
    """True when ``text`` reads as a shipped model's name (no path separators)."""
    return isinstance(text, str) and bool(_NAME.match(text))


def available() -> list[str]:
    """The names of the models installed under :data:`MODELS_DIR` (those with a record)."""
    if not MODELS_DIR.is_dir():
        return []
    return sorted(p.name for p in MODELS_DIR.iterdir() if (p / RECORD_FILE).is_file())


def bundle_dir(name_or_path) -> Path:
    """The bundle folder of ``name_or_path``: an existing path as it is, else a shipped
    model's folder when the text is a model name, else the path (the caller says it is
    missing, with :func:`missing_text`)."""
    path = Path(name_or_path).expanduser()
    if path.exists() or not is_model_name(str(name_or_path)):
        return path
    return MODELS_DIR / str(name_or_path)


def missing_text(name_or_path) -> str:
    """Why ``name_or_path`` opens nothing: no such folder, or a name that is not installed."""
    names = ", ".join(available()) or "none installed"
    if is_model_name(str(name_or_path)):
        what = ("a shipped model whose bundle is not installed" if name_or_path in SHIPPED
                else "no such bundle directory or shipped model")
        return (f"{what} (shipped models here: {names}; a bundle of your own run: python "
                f"-m experiments.export --checkpoint RUN --out DIR)")
    return f"no such bundle directory (or a shipped model's name: {names})"


def read_record(directory) -> dict:
    """``record.json`` of a bundle folder, or {} when it has none (any exported bundle)."""
    path = Path(directory) / RECORD_FILE
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return {}


def describe(record: dict, fallback: str = "") -> str:
    """One line naming the model, its training data, its accuracy and its limits, e.g.
    ``model: cornell (cornell_jacquard_cpu), trained on 70 images of ...; accuracy 60/70 ...
    (docs/...); limits: ...``; ``"model: <fallback>"`` for a bundle without a record."""
    if not record:
        return f"model: {fallback}"
    data = record.get("training_data") or {}
    acc = record.get("accuracy") or {}
    trained = data.get("description") or f"{data.get('n_images', '?')} images"
    text = f"model: {record.get('name', fallback)} ({record.get('recipe', '?')}), " \
           f"trained on {trained}"
    if acc.get("text"):
        text += f"; accuracy {acc['text']}"
        if acc.get("source"):
            text += f" ({acc['source']})"
    if record.get("limits"):
        text += f"; limits: {record['limits']}"
    return text
