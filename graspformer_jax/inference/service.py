"""The HTTP service over a :class:`~graspformer_jax.inference.predictor.Predictor` (aiohttp,
the optional extra ``serve``; ``python -m experiments.serve`` runs it).

    POST /predict    body: a PNG or JPEG image -> {"model", "image": {...}, "grasps": [...]}
                     query: max_grasps=N or all (at most the model's; read as the CLIs read
                     --max-grasps), draw=1 (adds the drawn PNG, base64, as
                     "drawing_png_base64")
    GET  /health     {"status": "ok", "model", "requests", "errors", "batches", "uptime_s"}
    GET  /model      the model's name, recipe, input size, categories, accuracy record,
                     limits, decoding settings, and the batch sizes compiled

Grasps are in the source image's pixels: ``x, y`` centre, ``w`` opening, ``h`` jaw size,
``theta_deg`` counter-clockwise on screen, ``class``, ``class_name`` (None for a one-class
model) and ``score``. Concurrent requests are batched: while the model runs, the requests
that arrive wait in a queue, and the next model call takes all of them (up to ``max_batch``,
padded to a power of two so that only a few batch shapes are ever compiled; all are compiled
before the service listens).

Bad input is answered with a 4xx and ``{"error": ...}``; the service stays up. Only PNG and
JPEG are read; the size is read from the file's header and an image over ``max_pixels`` is
refused (413) before it is decoded. Converted, and said in the response's
``image.conversions``: grayscale -> RGB (the grey value in each channel), 16-bit -> 8-bit
(value / 257, rounded), an alpha channel dropped (no compositing).
"""

from __future__ import annotations

import asyncio
import base64
import concurrent.futures
import dataclasses
import struct
import time

import cv2
import numpy as np
from aiohttp import web

from graspformer_jax import cli, viz
from graspformer_jax.data import transforms
from graspformer_jax.evaluation import decode

#: Content types ``/predict`` accepts. ``application/x-www-form-urlencoded`` is what
#: ``curl --data-binary @image.png`` sends unless told otherwise; the body is read as an
#: image whatever the type says (its first bytes decide).
ACCEPTED_TYPES = ("image/png", "image/jpeg", "application/octet-stream",
                  "application/x-www-form-urlencoded")
MAX_BODY_BYTES = 64 * 2**20
MAX_PIXELS = 50_000_000  # a 20,000 x 20,000 image (400 Mpx) is refused; a 8,000 x 6,000 one not
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_SOI = b"\xff\xd8"
# JPEG start-of-frame markers (they hold the image size): C0-CF but C4 (DHT), C8, CC (DAC).
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


class RequestError(Exception):
    """A request the service refuses: ``status`` (4xx) and a message for the client."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status
        self.message = message


# ----------------------------------------------------------------------------- images


def _jpeg_size(data: bytes) -> tuple[int, int]:
    """(width, height) from a JPEG's start-of-frame segment."""
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise RequestError(422, "a JPEG whose segments cannot be read")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # segments without a length
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2: i + 4])
        if marker in _JPEG_SOF and i + 9 <= len(data):
            height, width = struct.unpack(">HH", data[i + 5: i + 9])
            return width, height
        i += 2 + length
    raise RequestError(422, "a JPEG without a frame header (truncated?)")


def image_header(data: bytes) -> tuple[str, int, int]:
    """``(format, width, height)`` read from a PNG's or JPEG's header, without decoding;
    RequestError (415) for anything else."""
    if data.startswith(PNG_SIGNATURE):
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise RequestError(422, "a PNG without its IHDR header (truncated?)")
        width, height = struct.unpack(">II", data[16:24])
        return "png", width, height
    if data.startswith(JPEG_SOI):
        return ("jpeg", *_jpeg_size(data))
    raise RequestError(415, "the body is not a PNG or JPEG image (send the encoded file, "
                            "e.g. curl --data-binary @image.png)")


def to_rgb8(decoded: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """cv2's ``IMREAD_UNCHANGED`` result -> (H, W, 3) uint8 RGB and the conversions made."""
    notes = []
    image = decoded
    if image.dtype == np.uint16:
        image = np.round(image.astype(np.float32) / 257.0).astype(np.uint8)
        notes.append("16-bit -> 8-bit (value / 257)")
    elif image.dtype != np.uint8:
        raise RequestError(422, f"unsupported pixel type {image.dtype}")
    if image.ndim == 2 or image.shape[2] == 1:
        image = cv2.cvtColor(image.reshape(image.shape[:2]), cv2.COLOR_GRAY2RGB)
        notes.append("grayscale -> RGB")
    elif image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
        notes.append("alpha channel dropped")
    else:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return image, notes


def decode_body(data: bytes, max_pixels: int = MAX_PIXELS) -> tuple[np.ndarray, dict]:
    """An encoded PNG/JPEG -> ((H, W, 3) uint8 RGB, ``{"format", "width", "height",
    "conversions"}``); RequestError for an empty body, another format, or more than
    ``max_pixels`` pixels (checked on the header, before decoding)."""
    if not data:
        raise RequestError(400, "empty body: send a PNG or JPEG image")
    fmt, width, height = image_header(data)
    if width == 0 or height == 0:
        raise RequestError(422, f"the {fmt} header says {width}x{height} pixels")
    if width * height > max_pixels:
        raise RequestError(413, f"the image is {width}x{height} = {width * height:,} pixels, "
                                f"over this service's limit of {max_pixels:,}; send a smaller "
                                "image")
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if decoded is None:
        raise RequestError(422, f"the {fmt} image cannot be decoded (corrupt or truncated)")
    rgb, notes = to_rgb8(decoded)
    return rgb, {"format": fmt, "width": int(rgb.shape[1]), "height": int(rgb.shape[0]),
                 "conversions": notes}


# ----------------------------------------------------------------------------- batching


def batch_buckets(max_batch: int) -> tuple[int, ...]:
    """The batch sizes the model is run at: powers of two below ``max_batch``, and it."""
    sizes, b = [], 1
    while b < max_batch:
        sizes.append(b)
        b *= 2
    return (*sizes, int(max_batch))


@dataclasses.dataclass
class Stats:
    requests: int = 0
    errors: int = 0
    batches: dict = dataclasses.field(default_factory=dict)  # images per call -> calls
    started: float = dataclasses.field(default_factory=time.time)


class Batcher:
    """Runs the model on the queued model inputs, as many per call as are waiting (at most
    ``max_batch``), on one thread of its own so the event loop keeps serving."""

    def __init__(self, predictor, max_batch: int, stats: Stats):
        self.predictor, self.stats = predictor, stats
        self.single = getattr(predictor, "base", predictor)  # under a TTA wrapper, if any
        fixed = getattr(self.single, "batch", None)  # a bundle exported for one batch size
        self.buckets = (int(fixed),) if fixed else batch_buckets(max_batch)
        self.queue: asyncio.Queue = asyncio.Queue()
        self.device = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="model")

    async def detect(self, model_input: np.ndarray) -> np.ndarray:
        """(S, S, 3) model input -> its (K, 7) rows in input pixels."""
        future = asyncio.get_running_loop().create_future()
        await self.queue.put((model_input, future))
        return await future

    def _rows(self, inputs: np.ndarray) -> list[np.ndarray]:
        n = len(inputs)
        size = next(b for b in self.buckets if b >= n)
        padded = np.concatenate([inputs, np.zeros((size - n, *inputs.shape[1:]), np.uint8)])
        pred = self.predictor
        if getattr(pred, "device_candidates", True):  # decode only the real images
            out = {k: np.asarray(v)[:n] for k, v in pred.run_batch(padded).items()}
            return decode.select_candidates(out, **pred.settings.select_kwargs())
        return list(pred.detect_batch(padded)[0])[:n]

    async def run(self) -> None:
        """The batching loop (a task; cancelled when the service stops)."""
        loop = asyncio.get_running_loop()
        while True:
            items = [await self.queue.get()]
            while len(items) < self.buckets[-1] and not self.queue.empty():
                items.append(self.queue.get_nowait())
            inputs = np.stack([x for x, _ in items])
            self.stats.batches[len(items)] = self.stats.batches.get(len(items), 0) + 1
            try:
                rows = await loop.run_in_executor(self.device, self._rows, inputs)
            except Exception as err:  # a model failure answers its requests with a 500
                for _, future in items:
                    if not future.done():
                        future.set_exception(err)
                continue
            for (_, future), r in zip(items, rows, strict=True):
                if not future.done():
                    future.set_result(r)

    def warm_up(self) -> float:
        """Compile every batch size (before the service listens); returns the seconds."""
        return self.single.warm_up(self.buckets)  # TTA views run at the same shapes


# ----------------------------------------------------------------------------- the app


@dataclasses.dataclass
class Service:
    """What the handlers share: the predictor, its name, the batcher and the limits."""

    predictor: object
    name: str
    batcher: Batcher
    stats: Stats
    max_pixels: int = MAX_PIXELS

    def model_info(self) -> dict:
        p, record = self.predictor, getattr(self.predictor, "record", None) or {}
        return {"model": self.name, "recipe": record.get("recipe"),
                "input_size": int(p.image_size), "categories": p.class_names,
                "n_classes": int(p.n_classes), "accuracy": record.get("accuracy"),
                "limits": record.get("limits"),
                "training_data": {k: v for k, v in (record.get("training_data") or {}).items()
                                  if k != "source_ids"} or None,
                "reproduce": record.get("reproduce"), "origin": p.origin, "tta": p.tta,
                "decode": p.settings.select_kwargs(), "batch_sizes": list(self.batcher.buckets),
                "max_pixels": self.max_pixels}


def _error(status: int, message: str) -> web.Response:
    return web.json_response({"error": message, "status": status}, status=status)


def _max_grasps(query) -> int | None:
    """``?max_grasps=N`` or ``all`` (read as the CLIs read ``--max-grasps``); None: all."""
    text = query.get("max_grasps")
    if text is None:
        return None
    try:
        return cli.decode_value(cli.count_or_all(text))
    except ValueError as err:
        raise RequestError(400, f"max_grasps={text!r}: {err}") from None


def _records(rows: np.ndarray, class_names) -> list[dict]:
    records = decode.grasp_records(rows, class_names)
    for r in records:
        r.setdefault("class_name", None)
    return records


async def predict_handler(request: web.Request) -> web.Response:
    """``POST /predict``: an encoded image -> its grasps (see the module docstring)."""
    service: Service = request.app["service"]
    content_type = request.content_type if request.headers.get("Content-Type") else ""
    if content_type and content_type not in ACCEPTED_TYPES:
        raise RequestError(415, f"Content-Type {content_type!r} is not accepted; send the "
                                f"image as one of {', '.join(ACCEPTED_TYPES)}")
    keep = _max_grasps(request.query)
    draw = request.query.get("draw", "0").lower() in ("1", "true", "yes", "png")
    body = await request.read()
    loop = asyncio.get_running_loop()
    p = service.predictor
    rgb, info = await loop.run_in_executor(None, decode_body, body, service.max_pixels)
    model_input, box, crop_note = await loop.run_in_executor(None, p.prepare, rgb)
    t0 = time.perf_counter()
    rows = await service.batcher.detect(model_input)
    model_ms = 1000 * (time.perf_counter() - t0)
    rows = transforms.to_original(rows, box, p.image_size)[:keep]
    info = {**info, "crop_box": list(box), **({"crop_note": crop_note} if crop_note else {})}
    reply = {"model": service.name, "image": info,
             "grasps": _records(rows, p.class_names), "model_ms": round(model_ms, 1)}
    if draw:
        drawn = viz.draw_grasps(rgb, rows)
        ok, png = cv2.imencode(".png", cv2.cvtColor(drawn, cv2.COLOR_RGB2BGR))
        reply["drawing_png_base64"] = base64.b64encode(png.tobytes()).decode("ascii")
    return web.json_response(reply)


async def health_handler(request: web.Request) -> web.Response:
    """``GET /health``: up, and what it has served."""
    service: Service = request.app["service"]
    st = service.stats
    return web.json_response({"status": "ok", "model": service.name, "requests": st.requests,
                              "errors": st.errors, "queued": service.batcher.queue.qsize(),
                              "batches": {str(k): v for k, v in sorted(st.batches.items())},
                              "uptime_s": round(time.time() - st.started, 1)})


async def model_handler(request: web.Request) -> web.Response:
    """``GET /model``: what the model is (``Service.model_info``)."""
    return web.json_response(request.app["service"].model_info())


@web.middleware
async def json_errors(request: web.Request, handler):
    """Every refusal as a JSON ``{"error"}`` with its 4xx (aiohttp's own, e.g. an unknown
    path or a body over the size limit, included); a failure of the model as a 500."""
    stats: Stats = request.app["service"].stats
    stats.requests += 1
    try:
        return await handler(request)
    except RequestError as err:
        stats.errors += 1
        return _error(err.status, err.message)
    except web.HTTPException as err:
        if err.status < 400:
            raise
        stats.errors += 1
        return _error(err.status, err.reason if err.status != 413 else
                      f"the body is over this service's limit of "
                      f"{request.app['max_body_bytes']:,} bytes")
    except Exception as err:  # a bug or a model failure: said, and the service stays up
        stats.errors += 1
        return _error(500, f"internal error: {type(err).__name__}: {err}")


def make_app(service: Service, max_body_bytes: int = MAX_BODY_BYTES) -> web.Application:
    """The aiohttp application; the batcher runs while the app does."""
    app = web.Application(middlewares=[json_errors], client_max_size=max_body_bytes)
    app["service"], app["max_body_bytes"] = service, max_body_bytes
    app.add_routes([web.post("/predict", predict_handler), web.get("/health", health_handler),
                    web.get("/model", model_handler)])

    async def batching(app):
        task = asyncio.create_task(service.batcher.run())
        yield
        task.cancel()
        service.batcher.device.shutdown(wait=True)

    app.cleanup_ctx.append(batching)
    return app
