"""The HTTP service (experiments.serve) as a real subprocess on 127.0.0.1, spoken to with a
real HTTP client (aiohttp); and its pieces (image headers, conversions, batching) in process."""

import asyncio
import base64
import os
import signal
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

aiohttp = pytest.importorskip("aiohttp")  # the optional extra 'serve' (in 'dev')

from graspformer_jax import configs as config_lib  # noqa: E402
from graspformer_jax import inference  # noqa: E402
from graspformer_jax.inference import service  # noqa: E402
from graspformer_jax.inference.export import export_bundle  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SIZE = 64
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

    image_size, settings = 8, inference.DecodeSettings(max_grasps=1)

    def __init__(self):
        self.calls = []

    def run_batch(self, images):
        self.calls.append(len(images))
        time.sleep(0.3)
        b = len(images)
        mean = images.reshape(b, -1).mean(axis=1).astype(np.float32)
        grasps = np.zeros((b, 1, 5), np.float32)
        grasps[:, 0, :4] = np.stack([mean, mean, [4] * b, [2] * b], axis=1)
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
        first = asyncio.create_task(batcher.detect(images[0]))
        await asyncio.sleep(0.1)  # the first model call (0.3 s) is running now
        rest = [asyncio.create_task(batcher.detect(im)) for im in images[1:]]
        rows = await asyncio.gather(first, *rest)
        task.cancel()
        return rows

    rows = asyncio.run(go())
    assert fake.calls == [1, 4] and stats.batches == {1: 1, 4: 1}
    assert [float(r[0, 0]) for r in rows] == [10, 20, 30, 40, 50]
    assert service.batch_buckets(8) == (1, 2, 4, 8) and service.batch_buckets(6) == (1, 2, 4, 6)


# ----------------------------------------------------------------------------- the service


@pytest.fixture(scope="module")
def bundle(tmp_path_factory, random_params):
    cfg = config_lib.TrainConfig(data=config_lib.DataConfig(image_size=SIZE))
    out = tmp_path_factory.mktemp("serve") / "bundle"
    export_bundle(cfg, random_params(cfg.model, SIZE), out, top_k=20, crop="centre",
                  settings=inference.DecodeSettings(max_grasps=6), verify=False)
    return out


@pytest.fixture(scope="module")
def server(bundle):
    """``(process, base URL, lines printed)``: the service started as a user would."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "experiments.serve", "--checkpoint", str(bundle), "--port", "0",
         "--max-batch", "4", "--max-pixels", "10000000"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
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
    assert status == 200 and body["model"] == str(bundle)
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


def test_sigterm_stops_it_cleanly(server):
    """Last in this module: the fixture's service stops on SIGTERM with exit status 0."""
    proc, _, _ = server
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0, out
    assert "stopped:" in out and "Traceback" not in out
