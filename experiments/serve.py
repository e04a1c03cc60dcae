"""Serve grasps over HTTP: a shipped model or any bundle or checkpoint.

    pip install -e '.[serve]'
    python -m experiments.serve                         # the shipped cornell model, port 8080
    python -m experiments.serve --model scenes --port 9000
    python -m experiments.serve --checkpoint bundle/
    curl --data-binary @pcd0100r.png http://127.0.0.1:8080/predict

``GET /`` is a page for people: pick or drop an image and see the drawn grasps, their scores
and the JSON, with the model's name, accuracy record and limits. ``POST /predict`` takes a
PNG or JPEG body and answers JSON grasps in the image's own pixels (``x, y, w, h``,
``theta_deg``, ``class``, ``class_name``, ``score``; never one whose centre lies outside the
image) and the model's name; ``?max_grasps=N`` keeps fewer (``all``: every grasp the model
keeps, as ``--max-grasps all``), ``?min_score=S`` none scoring below S (default
``--min-score``), ``?draw=1`` adds the drawn grasps as a base64 PNG.
``GET /health`` and ``GET /model`` (recipe, input size, categories, accuracy record, limits,
the query parameters and their defaults). The model is compiled for every batch size it will
run at before the service listens, so the first request is as fast as the rest; ``ready:
http://HOST:PORT`` is printed then (a persistent compilation cache makes the next start
fast). Concurrent requests are batched into one model call. Bad input (not an image, empty,
a wrong content type, over ``--max-pixels``) gets a 4xx with a JSON error; grayscale, 16-bit
and RGBA images are converted (said in the response). SIGTERM or Ctrl-C: it stops listening,
answers the requests it has received (bodies still arriving included) within ``--grace-s``,
answers what is left then with a 503, and exits 0; a second signal ends the grace at once.
Details: ``inference/service.py``.
Exit status: 0 stopped, 2 bad arguments, checkpoint, or the server library missing.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import sys

from graspformer_jax.cli import (
    command,
    non_negative_number_arg,
    positive_count_arg,
    positive_number_arg,
    quiet_libraries,
    unit_interval_arg,
)
from graspformer_jax.errors import ConfigError
from graspformer_jax.inference.options import (
    add_decode_arguments,
    add_model_arguments,
    decode_overrides,
    model_line,
    open_cli_model,
)
from graspformer_jax.inference.tta import SPEC_HELP

DEFAULT_PORT = 8080
DEFAULT_MAX_BATCH = 8


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.serve",
                                description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_model_arguments(p)
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default: %(default)s, this machine only; "
                        "0.0.0.0 for every interface)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help="port (default: %(default)s; 0 picks a free one, printed)")
    p.add_argument("--max-batch", type=positive_count_arg, default=DEFAULT_MAX_BATCH,
                   help="most concurrent requests run in one model call (default: "
                        "%(default)s; 1 turns batching off)")
    p.add_argument("--max-pixels", type=positive_count_arg, default=None,
                   help="refuse images with more pixels than this, read from the header "
                        "(default: 50,000,000)")
    p.add_argument("--max-body-mb", type=positive_number_arg, default=None,
                   help="refuse request bodies larger than this many MiB (default: 64)")
    p.add_argument("--grace-s", type=non_negative_number_arg, default=None, metavar="S",
                   help="on SIGTERM / SIGINT, seconds to answer the requests received before "
                        "the rest get a 503 (default: 10)")
    p.add_argument("--min-score", type=unit_interval_arg, default=0.0, metavar="S",
                   help="return no grasp scoring below S, in [0, 1]: the default of "
                        "/predict?min_score= (default: %(default)s, every grasp)")
    add_decode_arguments(p)
    p.add_argument("--tta", default=None, metavar="SPEC",
                   help=f"{SPEC_HELP} (default: a bundle's own, else a single pass)")
    return p


def service_module():
    """``inference.service``, or a ConfigError saying how to install the server library."""
    try:  # aiohttp is the optional extra 'serve': imported only when serving
        from graspformer_jax.inference import service
    except ImportError as err:
        raise ConfigError(f"the service needs aiohttp ({err}); install it with "
                          "pip install -e '.[serve]'") from err
    return service


@command
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    service = service_module()
    quiet_libraries()
    predictor, where = open_cli_model(args.checkpoint, args.model, which=args.which,
                                      runtime=args.runtime, tta=args.tta, precompile=False)
    predictor.settings = dataclasses.replace(predictor.settings, **decode_overrides(args))
    print(model_line(predictor, where), flush=True)
    record = getattr(predictor, "record", None) or {}
    app, stats = build_app(service, predictor, record.get("name") or str(where), args)
    asyncio.run(service.serve_until_stopped(app, args.host, args.port))
    print(f"stopped: {stats.requests} requests, {stats.errors} refused or failed", flush=True)
    return 0


def build_app(service, predictor, name: str, args):
    """``(the aiohttp app, its Stats)``: the batcher compiled for its batch sizes."""
    stats = service.Stats()
    batcher = service.Batcher(predictor, args.max_batch, stats)
    print(f"compiling for batch sizes {list(batcher.buckets)} ...", flush=True)
    seconds = batcher.warm_up()
    print(f"compiled in {seconds:.1f} s", flush=True)
    grace = service.GRACE_S if args.grace_s is None else args.grace_s
    svc = service.Service(predictor, name, batcher, stats,
                          max_pixels=args.max_pixels or service.MAX_PIXELS,
                          min_score=args.min_score, drain=service.Drain(grace))
    body = int(args.max_body_mb * 2**20) if args.max_body_mb else service.MAX_BODY_BYTES
    return service.make_app(svc, body), stats


if __name__ == "__main__":
    sys.exit(main())
