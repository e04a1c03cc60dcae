"""Detect grasps in images with a shipped model, a checkpoint or an exported bundle.

    python -m experiments.predict pcd0100r.png                     # the shipped cornell model
    python -m experiments.predict --model scenes scene.jpg         # the multi-object model
    python -m experiments.predict --checkpoint runs/default images/ --viz out/
    python -m experiments.predict --frames run.mp4                 # or --frames a_folder/

Without ``--checkpoint`` the shipped ``cornell`` model is used (``--model NAME``: another
shipped model); a line on stderr names the model, its training data, its accuracy and its
limits. A folder among the images stands for its RGB images as the datasets lay them out
(``inference.frames.folder_images``: a VMRD tree's ``JPEGImages/``, Cornell's ``pcdNNNNr.png``
without its depth, Jacquard's ``*_RGB.png`` without its depth and masks, else every image file;
a note says what was left out). Images are read as RGB
(``data.readers.sample.read_rgb``, as ``Predictor.predict`` reads a path). The latest (final)
parameters of a workdir are used unless ``--which best``; the step is recorded per image
(``checkpoint``: step, best/latest, EMA or raw). A fixed crop box that does not fit an image,
or that was chosen for training images of another size (e.g. Cornell's 640x480 box on a
1024x1024 Jacquard view), is replaced by the centre crop with a printed note (recorded as
``crop_note``), or refused with ``--foreign-crop error``. ``--tta flip,rot90`` runs test-time
augmentation (a bundle exported with ``--tta`` runs its own unless ``--tta none``). The
decoding settings (grasps kept, threshold, NMS, ...) are the model's own (a bundle stores
them; ``DecodeSettings``' defaults otherwise) unless a flag sets one.

Prints JSON: per image its path, the label-free crop box ``[x0, y0, side]`` and the grasps
ranked by score, in the image's own pixels: ``x, y`` centre, ``w`` opening, ``h`` jaw size,
``theta_deg`` counter-clockwise on screen in [-90, 90), ``class`` and ``score``. With
``--viz OUT_DIR`` it writes ``<image stem>_grasps.png`` at the image's own resolution
(``evaluation.pictures.detection_figure``, as in ``experiments.eval``) with the best
``--viz-grasps`` (5) grasps drawn; the JSON keeps every grasp. ``--frames`` streams a video
file (OpenCV) or a folder of images, one frame at a time as a robot's loop would, and prints
one JSON line per frame (its grasps and milliseconds; with ``--viz`` its picture) and the
frames per second. An image that cannot be read (missing, or not decodable) is a
``warning:`` line naming it; the others are predicted and printed, and a closing ``error:``
line counts the failures. Exit status: 0 done, 2 bad arguments, checkpoint or an image that
could not be read (one ``error:`` line).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from graspformer_jax import viz
from graspformer_jax.cli import command, crop_arg, positive_count_arg, quiet_libraries
from graspformer_jax.errors import EXIT_BAD_INPUT, ConfigError
from graspformer_jax.evaluation.pictures import detection_figure
from graspformer_jax.inference.frames import (
    IMAGE_SUFFIXES,
    expand_images,
    iter_frames,
    read_images,
)
from graspformer_jax.inference.options import (
    add_decode_arguments,
    add_model_arguments,
    decode_overrides,
    model_line,
    open_cli_model,
)
from graspformer_jax.inference.predictor import FOREIGN_CROP_POLICIES
from graspformer_jax.inference.tta import SPEC_HELP


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.predict",
                                description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("images", nargs="*", metavar="IMAGE",
                   help="image files or folders of images (required unless --frames)")
    add_model_arguments(p)
    p.add_argument("--frames", default=None, metavar="VIDEO_OR_DIR",
                   help="stream a video file or a folder of images frame by frame; prints "
                        "grasps per frame and frames per second (default: off)")
    p.add_argument("--viz", default=None, metavar="OUT_DIR",
                   help="write detection PNGs here (default: none)")
    p.add_argument("--viz-grasps", type=positive_count_arg, default=VIZ_GRASPS, metavar="N",
                   help="grasps drawn in each --viz picture, the best first; the JSON keeps "
                        "every grasp --max-grasps asks for (default: %(default)s)")
    p.add_argument("--crop", type=crop_arg, default=None,
                   help="centre, pad, full or x0,y0,side (default: the bundle's, or the crop "
                        "the training data was prepared with, else centre)")
    add_decode_arguments(p)
    p.add_argument("--tta", default=None, metavar="SPEC",
                   help=f"{SPEC_HELP} (default: a bundle's own, else a single pass)")
    p.add_argument("--foreign-crop", default="centre", choices=FOREIGN_CROP_POLICIES,
                   help="a fixed crop that does not suit an image: use the centre crop and "
                        "say so (default), or stop with an error")
    return p


#: Grasps drawn in a --viz picture by default: the best few read at a glance (the JSON keeps
#: all of them).
VIZ_GRASPS = 5


@command
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not args.images and args.frames is None:
        raise ConfigError("give IMAGE files or folders, or --frames VIDEO_OR_DIR")
    if args.images and args.frames is not None:
        raise ConfigError(f"--frames {args.frames} streams its own frames; give the images "
                          f"({' '.join(args.images)}) without --frames, or run twice")
    quiet_libraries()
    if args.frames is None:
        paths, notes = expand_images(args.images)
        say(notes, "note")
        paths, images, failed = read_images(paths)
        say(failed, "warning")
        if not images:
            raise ConfigError(f"none of the {len(failed)} images could be read (named above)")
    predictor, where = open_cli_model(args.checkpoint, args.model, which=args.which,
                                      runtime=args.runtime, foreign_crop=args.foreign_crop,
                                      tta=args.tta)
    print(model_line(predictor, where), file=sys.stderr)
    predictor.settings = dataclasses.replace(predictor.settings, **decode_overrides(args))
    if args.frames is not None:
        return stream_frames(predictor, args.frames, args.crop, args.viz, args.viz_grasps)
    results = predictor.predict_arrays(images, crop=args.crop)  # a given --crop: as it is
    out = [entry_of(predictor, path, image, res, args.viz, args.viz_grasps)
           for path, image, res in zip(paths, images, results, strict=True)]
    print(format_predictions(out))
    return exit_status(len(failed), len(failed) + len(images))


def say(lines, kind: str) -> None:
    """Each line on stderr as ``<kind>: line``."""
    for line in lines:
        print(f"{kind}: {line}", file=sys.stderr)


def exit_status(n_failed: int, n_images: int) -> int:
    """0 when every image was read, else one ``error:`` line counting those that were not
    (each named in a warning above) and exit status 2."""
    if not n_failed:
        return 0
    print(f"error: {n_failed} of {n_images} images could not be read (named above); the "
          f"other {n_images - n_failed} were predicted", file=sys.stderr)
    return EXIT_BAD_INPUT


def picture(predictor, image, res, png: Path, title: str, top_n: int) -> tuple[Path, int]:
    """Write the detection figure of one prediction (its best ``top_n`` grasps drawn):
    ``(path written, grasps drawn)``."""
    drawn = min(int(top_n), len(res.grasps))
    panel = detection_figure(image, res.grasps, heatmap=res.heatmap, crop_box=res.crop_box,
                             class_names=predictor.class_names,
                             title=f"{title}: best {drawn} of {len(res.grasps)} grasps "
                                   f"(crop {list(res.crop_box)})", top_n=drawn)
    return viz.save_png(png, panel), drawn


def entry_of(predictor, path: Path, image, res, viz_dir, top_n: int = VIZ_GRASPS) -> dict:
    """One image's JSON entry (and its detection PNG under ``viz_dir``, if given)."""
    entry = {"image": str(path), "crop_box": list(res.crop_box),
             **({"crop_note": res.crop_note} if res.crop_note else {}),
             "checkpoint": predictor.origin, "tta": predictor.tta,
             "grasps": res.records(predictor.class_names)}
    if viz_dir:
        png, drawn = picture(predictor, image, res, Path(viz_dir) /
                             f"{Path(path).stem}_grasps.png", Path(path).name, top_n)
        entry.update(viz=str(png), viz_grasps=drawn)
    return entry


def stream_frames(predictor, source, crop, viz_dir=None, top_n: int = VIZ_GRASPS) -> int:
    """Predict frame by frame: one JSON line per frame (with ``--viz``, its picture), then
    the frames per second. A folder's unreadable image is a warning, counted at the end."""
    failed: list[str] = []
    t0, n = time.perf_counter(), 0
    for label, rgb in iter_frames(source, on_note=lambda t: say([t], "note"),
                                  on_skip=lambda t: (failed.append(t), say([t], "warning"))):
        t1 = time.perf_counter()
        res = predictor.predict_arrays([rgb], crop)[0]
        ms = 1000 * (time.perf_counter() - t1)
        n += 1
        line = {"frame": label, "ms": round(ms, 1),
                "grasps": res.records(predictor.class_names)}
        if viz_dir:
            name = Path(label).stem if label.lower().endswith(IMAGE_SUFFIXES) else \
                f"frame_{int(label.split()[-1]):06d}"
            line["viz"] = str(picture(predictor, rgb, res, Path(viz_dir) / f"{name}_grasps.png",
                                      label, top_n)[0])
        print(json.dumps(line), flush=True)
    seconds = time.perf_counter() - t0
    print(f"frames: {n} in {seconds:.2f} s: {n / seconds:.1f} frames/s (reading, model and "
          "decoding)", file=sys.stderr)
    return exit_status(len(failed), len(failed) + n)


def format_predictions(entries: list[dict]) -> str:
    """JSON with one grasp per line (valid JSON, easy to read)."""
    blocks = []
    for e in entries:
        head = json.dumps({k: v for k, v in e.items() if k != "grasps"})[:-1]
        grasps = ",\n".join(f"    {json.dumps(g)}" for g in e["grasps"])
        blocks.append(f'  {head}, "grasps": [\n{grasps}\n  ]}}' if grasps else
                      f'  {head}, "grasps": []}}')
    return "[\n" + ",\n".join(blocks) + "\n]"


if __name__ == "__main__":
    sys.exit(main())
