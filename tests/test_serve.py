"""The HTTP service (experiments.serve) as a real subprocess on 127.0.0.1, spoken to with a
real HTTP client (aiohttp); and its pieces (image headers, conversions, batching) in process."""

import asyncio
import base64
import json
import os
import re
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

aiohttp = pytest.importorskip("aiohttp")  # the optional extra 'serve' (in 'dev')

import browser  # noqa: E402  (tests/browser.py)

from graspformer_jax import configs as config_lib  # noqa: E402
from graspformer_jax import inference  # noqa: E402
from graspformer_jax.data import transforms  # noqa: E402
from graspformer_jax.evaluation import decode  # noqa: E402
from graspformer_jax.inference import service  # noqa: E402
from graspformer_jax.inference.export import export_bundle  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SIZE = 64
RECORD = {"name": "tiny-test", "recipe": "tiny",
          "accuracy": {"text": "untrained (random weights)", "source": "tests/test_serve.py"},
          "limits": "its weights are random: it finds nothing real"}
GRACE_S = 4.0  # the server fixture's --grace-s
IMAGE = ROOT / "graspformer_jax" / "assets" / "cornell_mini" / "01" / "pcd0105r.png"


def png_of_size(width: int, height: int) -> bytes:
    """A valid 1-bit grayscale PNG of ``width x height`` black pixels (a few hundred kB for
    20,000 x 20,000: what a decoder would expand to 400 M pixels)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    row = b"\x00" + bytes((width + 7) // 8)  # filter byte + packed bits
    raw = zlib.compress(row * height, 9)
    ihdr = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    return (service.PNG_SIGNATURE + chunk(b"IHDR", ihdr) + chunk(b"IDAT", raw)
            + chunk(b"IEND", b""))


# ----------------------------------------------------------------------------- pieces


def test_image_header_reads_png_and_jpeg_sizes_without_decoding():
    rgb = np.random.default_rng(0).integers(0, 256, (37, 53, 3), np.uint8)
    for ext, fmt in ((".png", "png"), (".jpg", "jpeg")):
        ok, data = cv2.imencode(ext, rgb)
        assert ok and service.image_header(data.tobytes()) == (fmt, 53, 37)
    big = png_of_size(20_000, 20_000)
    assert len(big) < 2_000_000 and service.image_header(big) == ("png", 20_000, 20_000)
    with pytest.raises(service.RequestError) as err:
        service.decode_body(big)
    assert err.value.status == 413 and "20000x20000" in err.value.message
    with pytest.raises(service.RequestError) as err:
        service.image_header(b"GIF89a....")
    assert err.value.status == 415


def test_conversions_are_made_and_said():
    rng = np.random.default_rng(1)
    gray = rng.integers(0, 256, (20, 30), np.uint8)
    rgb, notes = service.to_rgb8(gray)
    assert notes == ["grayscale -> RGB"] and np.array_equal(rgb, np.dstack([gray] * 3))
    deep = rng.integers(0, 65536, (20, 30, 3), np.uint16)  # BGR, 16 bit
    rgb, notes = service.to_rgb8(deep)
    assert notes == ["16-bit -> 8-bit (value / 257)"]
    np.testing.assert_array_equal(rgb, np.round(deep[:, :, ::-1] / 257).astype(np.uint8))
    bgra = rng.integers(0, 256, (20, 30, 4), np.uint8)
    rgb, notes = service.to_rgb8(bgra)
    assert notes == ["alpha channel dropped"] and np.array_equal(rgb, bgra[:, :, 2::-1])


class SlowPredictor:
    """A stand-in whose model call takes 0.3 s and whose grasps say which image they are."""

    image_size, settings, class_names = 8, inference.DecodeSettings(max_grasps=1), None

    def __init__(self):
        self.calls = []

    def run_batch(self, images):
        self.calls.append(len(images))
        time.sleep(0.3)
        b = len(images)
        x = images.reshape(b, -1).mean(axis=1).astype(np.float32) / 10  # 1 .. 5: inside
        grasps = np.zeros((b, 1, 5), np.float32)
        grasps[:, 0, :4] = np.stack([x, x, [4] * b, [2] * b], axis=1)
        return {"grasps": grasps, "classes": np.zeros((b, 1), np.int32),
                "scores": np.ones((b, 1), np.float32), "heatmap": np.zeros((b, 1, 1))}


def test_concurrent_requests_are_batched_in_one_model_call():
    """One request, then four more while its model call runs: the four that queued behind it
    run in one call; each gets its own image's grasp back."""
    fake = SlowPredictor()
    stats = service.Stats()

    async def go():
        batcher = service.Batcher(fake, 4, stats)
        task = asyncio.create_task(batcher.run())
        images = [np.full((8, 8, 3), v, np.uint8) for v in (10, 20, 30, 40, 50)]
        first = asyncio.create_task(batcher.submit(images[0], (0, 0, 8), 8, 8))
        await asyncio.sleep(0.1)  # the first model call (0.3 s) is running now
        rest = [asyncio.create_task(batcher.submit(im, (0, 0, 8), 8, 8)) for im in images[1:]]
        answers = await asyncio.gather(first, *rest)
        task.cancel()
        batcher.close()
        return answers

    answers = asyncio.run(go())
    assert fake.calls == [1, 4] and stats.batches == {1: 1, 4: 1}
    assert [float(rows[0, 0]) for rows, _ in answers] == [1, 2, 3, 4, 5]
    assert [records[0]["x"] for _, records in answers] == [1, 2, 3, 4, 5]
    assert service.batch_buckets(8) == (1, 2, 4, 8) and service.batch_buckets(6) == (1, 2, 4, 6)


def test_query_parameters_are_read_as_the_clis_read_their_flags():
    q = service.read_query({"max_grasps": "3", "min_score": "0.25", "draw": "1"})
    assert q == service.Query(max_grasps=3, min_score=0.25, draw=True)
    assert service.read_query({"max_grasps": "all"}, min_score=0.1) == service.Query(None, 0.1)
    for query, text in (({"min_score": "1.5"}, "min_score='1.5': expected a number in [0, 1]"),
                        ({"min_score": "nan"}, "expected a number in [0, 1]"),
                        ({"max_grasps": "0"}, "positive integer or 'all'"),
                        ({"max_grasp": "3"}, "unknown query parameter 'max_grasp'")):
        with pytest.raises(service.RequestError) as err:
            service.read_query(query)
        assert err.value.status == 400 and text in err.value.message


def test_no_grasp_outside_the_image_and_none_below_min_score(bundle):
    """A wide strip under the 'pad' crop: the model sees it letterboxed, and grasps it puts in
    the padding are not returned; the answer is the uncapped decoding's rows inside the image,
    by hand, then the cap; min_score keeps exactly the rows at or above it."""
    pred = inference.load(bundle, crop="pad")
    rgb = np.random.default_rng(3).integers(0, 256, (160, 400, 3), np.uint8)
    model_input, box, _ = pred.prepare(rgb)
    batcher = service.Batcher(pred, 1, service.Stats())
    out = batcher.network(model_input[None])[0]
    rows, records = batcher.answer(service.Job(model_input, box, 400, 160, service.Query(),
                                               None), out)
    every = decode.select_grasps(out["grasps"], out["classes"], out["scores"],
                                 **{**pred.settings.select_kwargs(), "max_grasps": None})
    every = transforms.to_original(every, box, pred.image_size)
    inside = [r for r in every if -0.5 <= r[0] < 399.5 and -0.5 <= r[1] < 159.5]
    assert 2 <= len(inside) < len(every)  # some were in the padding: the filter did something
    np.testing.assert_allclose(rows, np.array(inside[:6]).reshape(-1, 7))  # the bundle's cap
    assert [g["score"] for g in records] == pytest.approx(list(rows[:, 6]), abs=1e-4)
    floor = float(np.median(rows[:, 6]))
    kept, _ = batcher.answer(service.Job(model_input, box, 400, 160,
                                         service.Query(max_grasps=4, min_score=floor), None), out)
    want = [r for r in inside if r[6] >= floor][:4]
    np.testing.assert_allclose(kept, np.array(want).reshape(-1, 7))
    batcher.close()


# ----------------------------------------------------------------------------- the service


@pytest.fixture(scope="module")
def bundle(tmp_path_factory, random_params):
    cfg = config_lib.TrainConfig(data=config_lib.DataConfig(image_size=SIZE))
    out = tmp_path_factory.mktemp("serve") / "bundle"
    export_bundle(cfg, random_params(cfg.model, SIZE), out, top_k=20, crop="centre",
                  settings=inference.DecodeSettings(max_grasps=6), verify=False)
    (out / "record.json").write_text(json.dumps(RECORD))  # as a shipped model carries
    return out


def start_server(bundle, *extra) -> tuple[subprocess.Popen, str, list[str]]:
    """``(process, base URL, lines printed)``: the service started as a user would."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "experiments.serve", "--checkpoint", str(bundle), "--port", "0",
         *extra], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)})
    lines, url, deadline = [], None, time.time() + 600
    while url is None and time.time() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line.rstrip())
        if line.startswith("ready: "):
            url = line.split()[1]
    assert url, "the service did not start:\n" + "\n".join(lines)
    return proc, url, lines


@pytest.fixture(scope="module")
def server(bundle):
    """``(process, base URL, lines printed)`` of the module's service."""
    proc, url, lines = start_server(bundle, "--max-batch", "4", "--max-pixels", "10000000",
                                    "--grace-s", str(GRACE_S))
    yield proc, url, lines
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def request(method: str, url: str, **kwargs):
    """``(status, JSON body)`` of one request with a real HTTP client."""
    async def go():
        async with aiohttp.ClientSession() as session, \
                session.request(method, url, **kwargs) as resp:
            return resp.status, await resp.json()

    return asyncio.run(go())


def encoded(rgb: np.ndarray, ext: str = ".png") -> bytes:
    ok, data = cv2.imencode(ext, rgb[:, :, ::-1] if rgb.ndim == 3 else rgb)
    assert ok
    return data.tobytes()


def test_service_answers_what_the_predictor_gives(server, bundle):
    proc, url, lines = server
    assert any("compiled in" in ln for ln in lines)  # compiled before it said ready
    local = inference.load(bundle)
    rgb = cv2.imread(str(IMAGE))[:, :, ::-1]
    status, body = request("POST", f"{url}/predict", data=IMAGE.read_bytes(),
                           headers={"Content-Type": "image/png"})
    assert status == 200 and body["model"] == RECORD["name"]
    assert body["image"] == {"format": "png", "width": 640, "height": 480, "conversions": [],
                             "crop_box": [80, 0, 480]}
    want = local.predict(np.ascontiguousarray(rgb))
    assert len(body["grasps"]) == len(want) == 6  # the bundle's stored max_grasps
    for got, ref in zip(body["grasps"], want, strict=True):
        assert got["class_name"] is None
        for key in ("x", "y", "w", "h", "theta_deg", "score"):
            assert got[key] == pytest.approx(ref[key], abs=0.02)
        assert 0 <= got["x"] < 640 and 0 <= got["y"] < 480
    # curl --data-binary's default content type, fewer grasps, and the drawing
    status, body = request("POST", f"{url}/predict?max_grasps=2&draw=1",
                           data=IMAGE.read_bytes(),
                           headers={"Content-Type": "application/x-www-form-urlencoded"})
    assert status == 200 and len(body["grasps"]) == 2
    png = cv2.imdecode(np.frombuffer(base64.b64decode(body["drawing_png_base64"]), np.uint8),
                       cv2.IMREAD_COLOR)
    assert png.shape == (480, 640, 3)
    # max_grasps=all: no cap beyond the model's own, as --max-grasps all means on the CLIs
    status, body = request("POST", f"{url}/predict?max_grasps=all", data=IMAGE.read_bytes())
    assert status == 200 and len(body["grasps"]) == 6
    status, info = request("GET", f"{url}/model")
    assert status == 200 and info["input_size"] == SIZE and info["batch_sizes"] == [1, 2, 4]
    assert info["categories"] is None and info["decode"]["max_grasps"] == 6
    assert info["parameters"]["max_grasps"]["default"] == 6
    assert info["parameters"]["min_score"]["default"] == 0.0
    assert "[0, 1]" in info["parameters"]["min_score"]["means"]
    # min_score: the same grasps, less those scoring below it
    _, every = request("POST", f"{url}/predict", data=IMAGE.read_bytes())
    scores = sorted(g["score"] for g in every["grasps"])
    floor = (scores[2] + scores[3]) / 2
    status, body = request("POST", f"{url}/predict?min_score={floor}", data=IMAGE.read_bytes())
    assert status == 200 and body["grasps"] == [g for g in every["grasps"] if g["score"] >= floor]
    assert len(body["grasps"]) == 3


def test_converted_images_say_so_and_match_their_rgb(server, bundle):
    proc, url, _ = server
    local = inference.load(bundle)
    gray = cv2.imread(str(IMAGE), cv2.IMREAD_GRAYSCALE)
    status, body = request("POST", f"{url}/predict", data=encoded(gray))
    assert status == 200 and body["image"]["conversions"] == ["grayscale -> RGB"]
    want = local.predict(np.dstack([gray] * 3))
    assert [g["x"] for g in body["grasps"]] == pytest.approx([g["x"] for g in want], abs=0.02)
    deep = (cv2.imread(str(IMAGE)).astype(np.uint16) * 257)
    status, body = request("POST", f"{url}/predict", data=encoded(deep[:, :, ::-1]))
    assert status == 200 and body["image"]["conversions"] == ["16-bit -> 8-bit (value / 257)"]
    rgba = np.dstack([cv2.imread(str(IMAGE))[:, :, ::-1], np.full((480, 640), 7, np.uint8)])
    ok, data = cv2.imencode(".png", cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
    status, body = request("POST", f"{url}/predict", data=data.tobytes())
    assert status == 200 and body["image"]["conversions"] == ["alpha channel dropped"]
    status, body = request("POST", f"{url}/predict", data=encoded(rgba[:, :, :3], ".jpg"),
                           headers={"Content-Type": "image/jpeg"})
    assert status == 200 and body["image"]["format"] == "jpeg" and body["grasps"]


BAD = [
    ("not an image", b"hello, this is text", {}, 415, "not a PNG or JPEG"),
    ("empty body", b"", {}, 400, "empty body"),
    ("wrong content type", None, {"Content-Type": "application/json"}, 415, "Content-Type"),
    ("20,000 x 20,000 px", png_of_size(20_000, 20_000), {}, 413, "20000x20000"),
    ("truncated PNG", None, {}, 422, "cannot be decoded"),
    ("bad max_grasps", None, {"query": "?max_grasps=lots"}, 400, "max_grasps"),
    ("max_grasps=0", None, {"query": "?max_grasps=0"}, 400, "positive integer or 'all'"),
    ("max_grasps=-1", None, {"query": "?max_grasps=-1"}, 400, "positive integer or 'all'"),
]


@pytest.mark.parametrize("case", BAD, ids=[c[0] for c in BAD])
def test_bad_input_gets_a_json_4xx_and_the_service_stays_up(server, case):
    proc, url, _ = server
    _, data, headers, want_status, want_text = case
    headers = dict(headers)
    query = headers.pop("query", "")
    if data is None:
        data = IMAGE.read_bytes()
        if want_status == 422:
            data = data[:200]  # a real PNG's header, then nothing
    status, body = request("POST", f"{url}/predict{query}", data=data, headers=headers)
    assert status == want_status and want_text in body["error"], body
    status, health = request("GET", f"{url}/health")
    assert status == 200 and health["status"] == "ok" and proc.poll() is None


def test_unknown_path_is_a_json_404(server):
    _, url, _ = server
    status, body = request("GET", f"{url}/nothing")
    assert status == 404 and "error" in body


def test_concurrent_clients_are_all_answered(server, bundle):
    """Ten clients at once, each with its own image: every answer is its own image's."""
    _, url, _ = server
    local = inference.load(bundle)
    rng = np.random.default_rng(5)
    images = [rng.integers(0, 256, (90, 120, 3), np.uint8) for _ in range(10)]

    async def go():
        async with aiohttp.ClientSession() as session:
            async def one(rgb):
                async with session.post(f"{url}/predict", data=encoded(rgb)) as resp:
                    return resp.status, await resp.json()

            return await asyncio.gather(*(one(im) for im in images))

    answers = asyncio.run(go())
    for rgb, (status, body) in zip(images, answers, strict=True):
        want = local.predict(rgb)
        assert status == 200
        assert [g["x"] for g in body["grasps"]] == pytest.approx([g["x"] for g in want],
                                                                 abs=0.02)
    status, health = request("GET", f"{url}/health")
    assert sum(health["batches"].values()) >= 3  # every predict request ran in some call


def test_a_shipped_models_banner_and_model_info_say_its_limits():
    """``serve --model scenes`` prints the model line and answers ``GET /model`` with the
    limits its record carries (the same line predict prints)."""
    from graspformer_jax.inference.options import model_line

    pred = inference.load("scenes", precompile=False)
    limits = pred.record["limits"]
    assert "do not carry over to real photos" in limits
    assert f"limits: {limits}" in model_line(pred, "scenes")
    stats = service.Stats()
    svc = service.Service(pred, "scenes", service.Batcher(pred, 1, stats), stats)
    assert svc.model_info()["limits"] == limits


DROP = """([name, b64]) => {
  const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
  const dt = new DataTransfer();
  dt.items.add(new File([bytes], name, {type: "image/png"}));
  document.getElementById("drop").dispatchEvent(
      new DragEvent("drop", {dataTransfer: dt, bubbles: true, cancelable: true}));
}"""


def test_the_page_shows_an_images_grasps_in_a_real_browser(server, tmp_path):
    """GET / in headless Chromium: the model's name, accuracy and limits; a picked image's
    drawing, its grasps' table and JSON (the service's own answer); a dropped grayscale
    image; a text file's error; nothing asked of any other address, no script error."""
    sync_api = pytest.importorskip("playwright.sync_api")  # in the extra 'dev'
    browser.skip_or_fail_without_chromium(pytest)
    _, url, _ = server
    want = request("POST", f"{url}/predict?max_grasps=5", data=IMAGE.read_bytes())[1]
    gray = encoded(cv2.imread(str(IMAGE), cv2.IMREAD_GRAYSCALE))
    with sync_api.sync_playwright() as pw:
        context = browser.open_browser(pw, tmp_path / "profile")
        try:
            page = context.new_page()
            asked, problems = [], []
            page.on("request", lambda r: asked.append(r.url))
            page.on("pageerror", lambda err: problems.append(str(err)))
            page.on("console", lambda m: m.type == "error" and problems.append(m.text))
            page.goto(f"{url}/")
            page.wait_for_function("() => document.getElementById('model-name').textContent"
                                   f" === {RECORD['name']!r}")
            assert RECORD["accuracy"]["text"] in page.inner_text("#accuracy")
            assert RECORD["limits"] in page.inner_text("#limits")
            page.set_input_files("#file", str(IMAGE))
            page.wait_for_selector("#result:not([hidden])")
            shown = json.loads(page.inner_text("#json"))
            assert shown["grasps"] == want["grasps"] and len(want["grasps"]) == 5
            cells = page.locator("#grasps tbody tr").first.locator("td").all_inner_texts()
            assert cells[:2] == ["1", f"{want['grasps'][0]['score']:.3f}"]
            assert page.locator("#grasps tbody tr").count() == 5
            size = page.evaluate("[document.getElementById('drawing').naturalWidth, "
                                 "document.getElementById('drawing').naturalHeight]")
            assert size == [640, 480]
            page.evaluate(DROP, ["gray.png", base64.b64encode(gray).decode()])
            page.wait_for_function("() => document.getElementById('status').textContent"
                                   ".startsWith('gray.png')")
            assert "grayscale -> RGB" in page.inner_text("#status")
            page.set_input_files("#file", files=[{"name": "notes.txt", "mimeType": "text/plain",
                                                  "buffer": b"not an image"}])
            page.wait_for_selector("#status.error")
            assert "415" in page.inner_text("#status")
        finally:
            context.close()
    # the browser's own note of the text file's refusal, and nothing else (no CSP violation)
    assert problems == ["Failed to load resource: the server responded with a status of 415 "
                        "(Unsupported Media Type)"]
    assert asked and all(u.startswith(url) or u.startswith("data:") for u in asked), asked


def read_answer(sock: socket.socket) -> tuple[int, dict, dict]:
    """``(status, JSON body, headers)`` of one HTTP response read from ``sock``."""
    reader = sock.makefile("rb")
    status = int(reader.readline().split()[1])
    headers = {}
    for line in iter(reader.readline, b"\r\n"):
        name, _, value = line.decode().partition(":")
        headers[name.strip().lower()] = value.strip()
    return status, json.loads(reader.read(int(headers["content-length"]))), headers


def exchange(sock: socket.socket, data: bytes, seconds: float = 0.0, pieces: int = 20,
             sent: threading.Event | None = None) -> tuple[int, dict, dict]:
    """One ``POST /predict`` on ``sock``: the head, then the body in ``pieces`` spread over
    ``seconds``, sending no more once an answer has come (as curl does); ``sent`` is set
    once the body is out. Returns ``(status, JSON body, headers)``."""
    sock.sendall(b"POST /predict HTTP/1.1\r\nHost: test\r\nContent-Type: image/png\r\n"
                 b"Content-Length: %d\r\n\r\n" % len(data))
    step = -(-len(data) // pieces)
    for i in range(0, len(data), step):
        sock.sendall(data[i: i + step])
        if select.select([sock], [], [], seconds / pieces)[0]:
            break  # answered before the body was all sent
    if sent is not None:
        sent.set()
    return read_answer(sock)


class Upload(threading.Thread):
    """:func:`exchange` on a connection of its own, in a thread: ``status``, ``body`` and
    ``answered`` (``time.monotonic()``) once it has its answer; ``sent`` once the body is out."""

    def __init__(self, port: int, data: bytes, seconds: float = 0.0):
        super().__init__(daemon=True)
        self.port, self.data, self.seconds = port, data, seconds
        self.sent = threading.Event()
        self.status = self.body = self.answered = None

    def run(self):
        with socket.create_connection(("127.0.0.1", self.port), timeout=60) as sock:
            self.status, self.body, _ = exchange(sock, self.data, self.seconds,
                                                 sent=self.sent)
        self.answered = time.monotonic()


def wait_in_flight(url: str, n: int) -> None:
    """Until the service has ``n`` requests in flight besides the /health asking."""
    deadline = time.monotonic() + 30
    while request("GET", f"{url}/health")[1]["in_flight"] < n + 1:
        assert time.monotonic() < deadline, "the uploads never reached the service"
        time.sleep(0.05)


def test_a_second_ctrl_c_ends_the_grace_at_once(bundle):
    """SIGINT (Ctrl-C) starts the same stop; a second one answers what is left with a 503 at
    once instead of at the end of --grace-s (30 s here), and the service exits 0."""
    proc, url, _ = start_server(bundle, "--grace-s", "30")
    try:
        slow = Upload(int(url.rsplit(":", 1)[1]), IMAGE.read_bytes(), seconds=60)
        slow.start()
        wait_in_flight(url, 1)
        proc.send_signal(signal.SIGINT)
        time.sleep(0.5)
        second_at = time.monotonic()
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
        slow.join(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and time.monotonic() - second_at < 5, out
    assert slow.status == 503 and slow.answered - second_at < 2
    assert "drained: 0 of 1 answered, 1 refused (503)" in out and "Traceback" not in out


def test_sigterm_answers_what_it_received_then_exits(server):
    """Last in this module (it stops the fixture's service). SIGTERM while two uploads are
    still arriving slowly, twelve 2-megapixel JPEGs are in flight (decoding, queued for the
    model or in it, four a call) and a kept-alive connection is idle: it stops listening at
    once; the upload that ends within --grace-s, the twelve and a new request on the
    kept-alive connection are answered 200 (with Connection: close), the upload still
    arriving at the deadline a 503 then; it exits 0 within grace + 2 s."""
    proc, url, _ = server
    port = int(url.rsplit(":", 1)[1])
    png = IMAGE.read_bytes()
    big = encoded(np.random.default_rng(7).integers(0, 256, (1200, 1600, 3), np.uint8), ".jpg")
    kept = socket.create_connection(("127.0.0.1", port), timeout=60)
    assert exchange(kept, png)[0] == 200  # kept alive, idle now
    finishing, too_slow = Upload(port, png, seconds=1.5), Upload(port, png, seconds=60)
    queue = [Upload(port, big) for _ in range(12)]
    for upload in (finishing, too_slow):
        upload.start()
    wait_in_flight(url, 2)
    for upload in queue:
        upload.start()
    for upload in queue:
        assert upload.sent.wait(60)
    stopped_at = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    time.sleep(0.3)
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.1", port), timeout=5)
    status, body, headers = exchange(kept, png)
    assert status == 200 and "grasps" in body and headers["connection"] == "close"
    out, _ = proc.communicate(timeout=GRACE_S + 30)
    exit_s = time.monotonic() - stopped_at
    for upload in (finishing, too_slow, *queue):
        upload.join(10)
    assert proc.returncode == 0 and exit_s <= GRACE_S + 2, (exit_s, out)
    assert finishing.status == 200 and "grasps" in finishing.body
    assert [u.status for u in queue] == [200] * 12 and all("grasps" in u.body for u in queue)
    assert too_slow.status == 503 and "--grace-s" in too_slow.body["error"]
    assert GRACE_S - 0.5 <= too_slow.answered - stopped_at <= GRACE_S + 1, out
    in_flight = int(re.search(r"stopping: (\d+) requests in flight", out).group(1))
    received = int(re.search(r"drained: \d+ of (\d+) answered", out).group(1))
    late = sum(u.answered > stopped_at for u in queue)  # the queue was still at work
    assert late >= 3 and in_flight >= 2 and received >= 2 + late, out
    assert f"drained: {received - 1} of {received} answered, 1 refused (503)" in out
    assert "stopped:" in out and "Traceback" not in out
    kept.close()
