"""The HTTP service over a :class:`~graspformer_jax.inference.predictor.Predictor` (aiohttp,
the optional extra ``serve``; ``python -m experiments.serve`` runs it).

    GET  /           a page for people: pick or drop an image, see the drawn grasps, their
                     scores and the JSON, with the model's name, accuracy and limits
    POST /predict    body: a PNG or JPEG image -> {"model", "image": {...}, "grasps": [...]}
                     query (:data:`QUERY_PARAMETERS`, also in ``GET /model``): max_grasps=N
                     or all, min_score=S, draw=1 (adds the drawn PNG, base64, as
                     "drawing_png_base64")
    GET  /health     {"status", "model", "requests", "errors", "in_flight", "queued",
                     "batches", "uptime_s"}
    GET  /model      the model's name, recipe, input size, categories, accuracy record,
                     limits, decoding settings, the query parameters and the batch sizes

Grasps are in the source image's pixels: ``x, y`` centre, ``w`` opening, ``h`` jaw size,
``theta_deg`` counter-clockwise on screen, ``class``, ``class_name`` (None for a one-class
model) and ``score``; a grasp whose centre lies outside the image (a crop that pads it) is
never returned. Concurrent requests are batched (:class:`Batcher`): while the model runs, the
requests that arrive wait in a queue, and the next model call takes all of them (up to
``max_batch``, padded to a power of two so that only a few batch shapes are ever compiled;
all are compiled before the service listens); the post-processing of the whole batch (NMS,
the map back to source pixels, the filters, the records) runs with it on the model's thread,
and the images are decoded on threads of their own, so the event loop only reads requests
and writes answers.

Stopping (:class:`Drain`): on SIGTERM or SIGINT the service stops listening, answers every
request already received (a body still arriving included) within the grace period, answers
what is left then with a 503 JSON error, and exits 0; a request that arrives meanwhile on a
connection already open is answered too, and every answer closes its connection.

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
import os
import signal
import struct
import time
from pathlib import Path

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


# ----------------------------------------------------------------------------- queries

#: ``POST /predict``'s query parameters and what each means (``GET /model`` lists them with
#: their defaults); max_grasps and min_score are read as the CLIs read --max-grasps and
#: --score-threshold (``graspformer_jax.cli``).
QUERY_PARAMETERS = {
    "max_grasps": "most grasps returned: a positive integer or 'all' (read as --max-grasps); "
                  "never more than the model keeps (decode.max_grasps)",
    "min_score": "no grasp scoring below this is returned: a number in [0, 1] (read as "
                 "--score-threshold); the score as returned, after any rank decay",
    "draw": "1 adds the image with the grasps drawn, a base64 PNG, as drawing_png_base64",
}


@dataclasses.dataclass(frozen=True)
class Query:
    """What one request asks for: at most ``max_grasps`` grasps (None: the model's cap),
    none scoring below ``min_score``, and the drawing (``draw``)."""

    max_grasps: int | None = None
    min_score: float = 0.0
    draw: bool = False


def read_query(query, min_score: float = 0.0) -> Query:
    """``POST /predict``'s query parameters -> :class:`Query` (``min_score``: the service's
    default); RequestError (400) naming the parameter for a bad value or an unknown name."""
    unknown = sorted(set(query) - set(QUERY_PARAMETERS))
    if unknown:
        raise RequestError(400, f"unknown query parameter {unknown[0]!r}; /predict takes "
                                f"{', '.join(QUERY_PARAMETERS)}")
    values = {"min_score": min_score}
    for name, read in (("max_grasps", cli.count_or_all), ("min_score", cli.unit_interval)):
        text = query.get(name)
        if text is not None:
            try:
                values[name] = cli.decode_value(read(text))
            except ValueError as err:
                raise RequestError(400, f"{name}={text!r}: {err}") from None
    draw = query.get("draw", "0").lower() in ("1", "true", "yes", "png")
    return Query(values.get("max_grasps"), values["min_score"], draw)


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


def box_inside(box, width: int, height: int) -> bool:
    """Whether the crop box ``(x0, y0, side)`` lies within a ``width x height`` image."""
    x0, y0, side = box
    return x0 >= 0 and y0 >= 0 and x0 + side <= width and y0 + side <= height


def combined_cap(model_cap: int | None, asked: int | None) -> int | None:
    """The fewer of the model's ``max_grasps`` and the request's (None: no cap)."""
    caps = [c for c in (model_cap, asked) if c is not None]
    return min(caps) if caps else None


def grasp_records(rows: np.ndarray, class_names) -> list[dict]:
    """(K, 7) rows -> the JSON records, ``class_name`` None for a one-class model."""
    records = decode.grasp_records(rows, class_names)
    for r in records:
        r.setdefault("class_name", None)
    return records


@dataclasses.dataclass
class Job:
    """One image on its way through the :class:`Batcher`: the (S, S, 3) uint8 model input,
    its crop box ``(x0, y0, side)`` in the ``width x height`` source image, the request's
    :class:`Query`, and the future its answer is set on (:meth:`Batcher.answer`)."""

    model_input: np.ndarray
    box: tuple
    width: int
    height: int
    query: Query
    future: asyncio.Future


class Batcher:
    """Runs the model on the queued jobs, as many per call as are waiting (at most
    ``max_batch``), and each batch's post-processing (:meth:`answer`: NMS, source pixels,
    filters, records) in the same call, on a thread of its own ("model"), so that the event
    loop only reads requests and writes answers. (A second thread that post-processed one
    batch while the next was in the network served the same requests/s on 2 CPU cores:
    benchmarks/results/serve_post_thread.md.)"""

    def __init__(self, predictor, max_batch: int, stats: Stats):
        self.predictor, self.stats = predictor, stats
        self.single = getattr(predictor, "base", predictor)  # under a TTA wrapper, if any
        fixed = getattr(self.single, "batch", None)  # a bundle exported for one batch size
        self.buckets = (int(fixed),) if fixed else batch_buckets(max_batch)
        self.device_candidates = getattr(predictor, "device_candidates", True)  # not TTA
        self.queue: asyncio.Queue = asyncio.Queue()
        self.device = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="model")

    async def submit(self, model_input: np.ndarray, box, width: int, height: int,
                     query: Query = Query()) -> tuple[np.ndarray, list[dict]]:
        """One image's ``(rows, records)``: (K, 7) rows in source pixels and their JSON."""
        job = Job(model_input, tuple(box), int(width), int(height), query,
                  asyncio.get_running_loop().create_future())
        await self.queue.put(job)
        return await job.future

    def network(self, inputs: np.ndarray) -> list:
        """(n, S, S, 3) model inputs, padded to the next batch size -> per image its
        candidates (a dict of arrays) or, under a TTA wrapper, its decoded (K, 7) rows in
        input pixels (uncapped: :meth:`answer` caps them)."""
        n = len(inputs)
        size = next(b for b in self.buckets if b >= n)
        padded = np.concatenate([inputs, np.zeros((size - n, *inputs.shape[1:]), np.uint8)])
        if self.device_candidates:
            out = {k: np.asarray(v) for k, v in self.predictor.run_batch(padded).items()}
            return [{k: v[i] for k, v in out.items()} for i in range(n)]
        uncapped = dataclasses.replace(self.predictor.settings, max_grasps=None)
        return list(self.predictor.detect_batch(padded, uncapped)[0])[:n]

    def answer(self, job: Job, output) -> tuple[np.ndarray, list[dict]]:
        """One job's ``(rows, records)`` from its :meth:`network` output: NMS (capped early
        unless the crop pads the image), source pixels, no centre outside the image, no score
        below ``min_score``, at most the cap."""
        p = self.predictor
        cap = combined_cap(p.settings.max_grasps, job.query.max_grasps)
        rows = output
        if isinstance(output, dict):
            kwargs = p.settings.select_kwargs()
            kwargs["max_grasps"] = cap if box_inside(job.box, job.width, job.height) else None
            rows = decode.select_grasps(output["grasps"], output["classes"], output["scores"],
                                        **kwargs)
        rows = transforms.to_original(rows, job.box, p.image_size)
        keep = (transforms.centres_inside(rows, job.width, job.height)
                & (rows[:, 6] >= job.query.min_score))
        rows = rows[keep][:cap]
        return rows, grasp_records(rows, p.class_names)

    def finish(self, jobs: list[Job], outputs: list) -> list:
        """Each job's answer, or the exception it raised."""
        answers = []
        for job, output in zip(jobs, outputs, strict=True):
            try:
                answers.append(self.answer(job, output))
            except Exception as err:  # answered as that request's 500
                answers.append(err)
        return answers

    def answer_batch(self, jobs: list[Job], inputs: np.ndarray) -> list:
        """:meth:`network` then :meth:`finish` (on the model thread)."""
        return self.finish(jobs, self.network(inputs))

    async def _next_batch(self) -> list[Job]:
        """The jobs waiting now, at least one and at most the largest batch; those whose
        request is gone (answered 503 at a stop) are left out."""
        jobs: list[Job] = []
        while not jobs:
            jobs = [await self.queue.get()]
            while len(jobs) < self.buckets[-1] and not self.queue.empty():
                jobs.append(self.queue.get_nowait())
            jobs = [j for j in jobs if not j.future.done()]
        return jobs

    async def run(self) -> None:
        """The batching loop (a task; cancelled when the service stops)."""
        loop = asyncio.get_running_loop()
        while True:
            jobs = await self._next_batch()
            self.stats.batches[len(jobs)] = self.stats.batches.get(len(jobs), 0) + 1
            inputs = np.stack([j.model_input for j in jobs])
            try:
                answers = await loop.run_in_executor(self.device, self.answer_batch, jobs,
                                                     inputs)
            except Exception as err:  # a model failure answers its requests with a 500
                answers = [err] * len(jobs)
            settle(jobs, answers)

    def warm_up(self) -> float:
        """Compile every batch size (before the service listens); returns the seconds."""
        # on the model thread, whose malloc arena then holds the calls' buffers already
        return self.device.submit(self.single.warm_up, self.buckets).result()

    def close(self) -> None:
        """Wait for the model call in progress, if any."""
        self.device.shutdown(wait=True)


def settle(jobs: list[Job], answers: list) -> None:
    """Set each job's future to its answer (an exception: raised in its handler), unless
    its request is gone."""
    for job, answer in zip(jobs, answers, strict=True):
        if job.future.done():
            continue
        if isinstance(answer, BaseException):
            job.future.set_exception(answer)
        else:
            job.future.set_result(answer)


# ----------------------------------------------------------------------------- stopping

#: ``--grace-s``: seconds a stopping service gives the requests it has received.
GRACE_S = 10.0


class Drain:
    """The requests in flight and the stop. :meth:`run` wraps each request's handling;
    :meth:`stop` (on SIGTERM / SIGINT, once the service listens no more) waits up to
    ``grace_s`` for the requests in flight, those that arrive meanwhile on connections
    already open included (each answered with ``Connection: close``), then answers the rest
    with a 503; :meth:`expire` (a second signal) ends the grace at once. ``received`` counts
    the requests handled during the stop, ``refused`` those answered 503 at the deadline."""

    def __init__(self, grace_s: float = GRACE_S):
        self.grace_s = float(grace_s)
        self.stopping = False
        self.in_flight = self.received = self.refused = 0
        self._idle: asyncio.Event | None = None  # made in the event loop, on first use
        self._deadline: asyncio.Future | None = None

    def _ready(self) -> None:
        if self._idle is None:
            self._idle = asyncio.Event()
            self._idle.set()
            self._deadline = asyncio.get_running_loop().create_future()

    async def run(self, handling):
        """Await the coroutine ``handling`` (a request's handler) unless the deadline comes
        first: then it is cancelled and the request answered 503."""
        self._ready()
        if self._deadline.done():
            handling.close()
            raise RequestError(503, "the service is stopping and takes no new requests")
        self.received += self.stopping  # one that arrived on an open connection meanwhile
        task = asyncio.ensure_future(handling)
        self.in_flight += 1
        self._idle.clear()
        try:
            await asyncio.wait((task, self._deadline), return_when=asyncio.FIRST_COMPLETED)
        except asyncio.CancelledError:
            task.cancel()
            raise
        finally:
            self.in_flight -= 1
            if self.in_flight == 0:
                self._idle.set()
        if task.done():
            return task.result()
        task.cancel()
        self.refused += 1
        raise RequestError(503, "the service stopped before this request was answered (it "
                                f"gave the requests in flight {self.grace_s:g} s, --grace-s)")

    async def stop(self) -> None:
        """Take no new request, wait up to ``grace_s`` for those in flight, then answer what
        is left with a 503."""
        self._ready()
        self.stopping = True
        self.received = self.in_flight
        try:
            await asyncio.wait_for(self._idle.wait(), self.grace_s)
        except asyncio.TimeoutError:
            self.expire()
            await self._idle.wait()

    def expire(self) -> None:
        """End the grace now: every request in flight is answered 503."""
        self._ready()
        if not self._deadline.done():
            self._deadline.set_result(None)


# ----------------------------------------------------------------------------- the app

#: Threads that decode, crop and draw images (:attr:`Service.readers`): one per core. More
#: would not decode faster, and hold more decoded images at once (asyncio's default pool has
#: cores + 4 threads: six 50-megapixel images, 900 MB, on 2 cores).
READ_THREADS = os.cpu_count() or 2

#: The page ``GET /`` serves: one file, its style and script inline.
PAGE = Path(__file__).resolve().parents[1] / "assets" / "serve_page.html"
#: What the page may load: only this service (the drawing comes back as a data: URL).
PAGE_POLICY = ("default-src 'none'; connect-src 'self'; img-src 'self' data:; "
               "style-src 'unsafe-inline'; script-src 'unsafe-inline'; base-uri 'none'; "
               "form-action 'none'")


@dataclasses.dataclass
class Service:
    """What the handlers share: the predictor, its name, the batcher, the stop, the limits,
    the default ``min_score`` and the threads that read images (:data:`READ_THREADS`)."""

    predictor: object
    name: str
    batcher: Batcher
    stats: Stats
    max_pixels: int = MAX_PIXELS
    min_score: float = 0.0
    drain: Drain = dataclasses.field(default_factory=Drain)
    readers: concurrent.futures.ThreadPoolExecutor = dataclasses.field(
        default_factory=lambda: concurrent.futures.ThreadPoolExecutor(
            READ_THREADS, thread_name_prefix="read"))

    def read_image(self, body: bytes) -> tuple[np.ndarray, dict, np.ndarray, tuple]:
        """An encoded image -> (RGB image, ``image`` info, model input, crop box)."""
        rgb, info = decode_body(body, self.max_pixels)
        model_input, box, crop_note = self.predictor.prepare(rgb)
        info = {**info, "crop_box": list(box), **({"crop_note": crop_note} if crop_note else {})}
        return rgb, info, model_input, box

    def parameters(self) -> dict:
        """``POST /predict``'s query parameters: what each means and its default here."""
        cap = self.predictor.settings.max_grasps
        defaults = {"max_grasps": cli.ALL if cap is None else cap,
                    "min_score": self.min_score, "draw": 0}
        return {k: {"default": defaults[k], "means": text}
                for k, text in QUERY_PARAMETERS.items()}

    def model_info(self) -> dict:
        p, record = self.predictor, getattr(self.predictor, "record", None) or {}
        return {"model": self.name, "recipe": record.get("recipe"),
                "input_size": int(p.image_size), "categories": p.class_names,
                "n_classes": int(p.n_classes), "accuracy": record.get("accuracy"),
                "limits": record.get("limits"),
                "training_data": {k: v for k, v in (record.get("training_data") or {}).items()
                                  if k != "source_ids"} or None,
                "reproduce": record.get("reproduce"), "origin": p.origin, "tta": p.tta,
                "decode": p.settings.select_kwargs(), "parameters": self.parameters(),
                "batch_sizes": list(self.batcher.buckets), "max_pixels": self.max_pixels,
                "grace_s": self.drain.grace_s}


def _error(status: int, message: str) -> web.Response:
    return web.json_response({"error": message, "status": status}, status=status)


def drawing_png(rgb: np.ndarray, rows: np.ndarray) -> str:
    """The image with its (K, 7) grasps drawn (``viz.draw_grasps``), a base64 PNG."""
    drawn = viz.draw_grasps(rgb, rows)
    ok, png = cv2.imencode(".png", cv2.cvtColor(drawn, cv2.COLOR_RGB2BGR))
    return base64.b64encode(png.tobytes()).decode("ascii")


def _check_content_type(request: web.Request) -> None:
    content_type = request.content_type if request.headers.get("Content-Type") else ""
    if content_type and content_type not in ACCEPTED_TYPES:
        raise RequestError(415, f"Content-Type {content_type!r} is not accepted; send the "
                                f"image as one of {', '.join(ACCEPTED_TYPES)}")


async def predict_handler(request: web.Request) -> web.Response:
    """``POST /predict``: an encoded image -> its grasps (see the module docstring)."""
    service: Service = request.app["service"]
    _check_content_type(request)
    query = read_query(request.query, service.min_score)
    body = await request.read()
    loop = asyncio.get_running_loop()
    rgb, info, model_input, box = await loop.run_in_executor(service.readers,
                                                             service.read_image, body)
    del body
    t0 = time.perf_counter()
    rows, records = await service.batcher.submit(model_input, box, info["width"],
                                                 info["height"], query)
    reply = {"model": service.name, "image": info, "grasps": records,
             "model_ms": round(1000 * (time.perf_counter() - t0), 1)}
    if query.draw:
        reply["drawing_png_base64"] = await loop.run_in_executor(service.readers, drawing_png,
                                                                 rgb, rows)
    return web.json_response(reply)


async def health_handler(request: web.Request) -> web.Response:
    """``GET /health``: up, and what it has served."""
    service: Service = request.app["service"]
    st = service.stats
    return web.json_response({"status": "stopping" if service.drain.stopping else "ok",
                              "model": service.name, "requests": st.requests,
                              "errors": st.errors, "in_flight": service.drain.in_flight,
                              "queued": service.batcher.queue.qsize(),
                              "batches": {str(k): v for k, v in sorted(st.batches.items())},
                              "uptime_s": round(time.time() - st.started, 1)})


async def model_handler(request: web.Request) -> web.Response:
    """``GET /model``: what the model is (``Service.model_info``)."""
    return web.json_response(request.app["service"].model_info())


async def page_handler(request: web.Request) -> web.Response:
    """``GET /``: the page for people (:data:`PAGE`), allowed to load nothing from
    elsewhere (:data:`PAGE_POLICY`)."""
    return web.Response(body=request.app["page"], content_type="text/html", charset="utf-8",
                        headers={"Content-Security-Policy": PAGE_POLICY,
                                 "Cache-Control": "no-cache"})


@web.middleware
async def json_errors(request: web.Request, handler):
    """Every refusal as a JSON ``{"error"}`` with its 4xx (aiohttp's own, e.g. an unknown
    path or a body over the size limit, included); a failure of the model as a 500; each
    request's handling under the :class:`Drain` (503 once the service is stopping)."""
    service: Service = request.app["service"]
    service.stats.requests += 1
    try:
        response = await service.drain.run(handler(request))
    except RequestError as err:
        response = _error(err.status, err.message)
    except web.HTTPException as err:
        if err.status < 400:
            raise
        response = _error(err.status, err.reason if err.status != 413 else
                          f"the body is over this service's limit of "
                          f"{request.app['max_body_bytes']:,} bytes")
    except Exception as err:  # a bug or a model failure: said, and the service stays up
        response = _error(500, f"internal error: {type(err).__name__}: {err}")
    if response.status >= 400:
        service.stats.errors += 1
    if service.drain.stopping:
        response.force_close()  # no keep-alive: the connection closes after this answer
    return response


def make_app(service: Service, max_body_bytes: int = MAX_BODY_BYTES) -> web.Application:
    """The aiohttp application; the batcher runs while the app does."""
    app = web.Application(middlewares=[json_errors], client_max_size=max_body_bytes)
    app["service"], app["max_body_bytes"] = service, max_body_bytes
    app["page"] = PAGE.read_bytes()
    app.add_routes([web.get("/", page_handler), web.post("/predict", predict_handler),
                    web.get("/health", health_handler), web.get("/model", model_handler)])

    async def batching(app):
        task = asyncio.create_task(service.batcher.run())
        yield
        task.cancel()
        service.batcher.close()
        service.readers.shutdown(wait=True)

    app.cleanup_ctx.append(batching)
    return app


# ----------------------------------------------------------------------------- running

#: Seconds a stopped service's connections get to finish writing their answers (and to
#: read the rest of a body still arriving after its 503, so the client sees the answer).
LINGER_S = 0.5


async def serve_until_stopped(app: web.Application, host: str, port: int) -> None:
    """Listen on ``host:port``, print ``ready: URL``, serve until SIGTERM or SIGINT, then
    drain (:class:`Drain`; a second signal ends the grace at once) and return."""
    runner = web.AppRunner(app, handle_signals=False, access_log=None,
                           shutdown_timeout=LINGER_S)
    await runner.setup()
    site = web.TCPSite(runner, host, port)
    await site.start()
    bound = runner.addresses[0][1]  # the port given, or the free one picked for 0
    drain: Drain = app["service"].drain
    stop = asyncio.Event()

    def on_signal() -> None:
        if stop.is_set():
            drain.expire()
        stop.set()

    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, on_signal)
    print(f"ready: http://{host}:{bound}", flush=True)
    await stop.wait()
    print(f"stopping: {drain.in_flight} requests in flight, {drain.grace_s:g} s to answer "
          "them (a second signal: at once)", flush=True)
    await site.stop()  # listen no more
    await drain.stop()
    await runner.cleanup()
    print(f"drained: {drain.received - drain.refused} of {drain.received} answered, "
          f"{drain.refused} refused (503) at the deadline", flush=True)
