"""`sofdata view`: the static copy and the local server answer the same paths; the page works in headless
Chromium (Debian's package, driven by Playwright): it loads, the slider changes the frame, the flow panel
shows the chosen version, and a saved screenshot is not blank."""

import json
import shutil
import sys
import threading
import urllib.error
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest

import sofdata

sys.path.insert(0, str(Path(__file__).parents[1] / "export"))
from lerobot_store import build_store, flow_field

CHROMIUM = Path("/usr/bin/chromium")


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("view") / "s.zarr"
    store = build_store(path)
    store.register_product("flow", "coarse", {"estimator": {"name": "synthetic-coarse", "version": "1"}})
    with store.product_writer("a-0", "flow", "coarse") as pw:  # a second version, on one episode
        pw.append("flow", (-3 * flow_field(11, seed=5)).astype(np.float16))
        pw.write("index", np.stack([np.arange(11), np.arange(1, 12)], 1).astype(np.int32))
        pw.commit({"kind": "flow"})
    return path


def _doc(path: Path, name: str) -> dict:
    return _doc_text(path.read_bytes(), name)


def _decode(body: bytes) -> np.ndarray:
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


@pytest.fixture(scope="module")
def static_dir(store_path, tmp_path_factory):
    from typer.testing import CliRunner

    from sofdata.cli.app import app

    out = tmp_path_factory.mktemp("site") / "viewer"
    r = CliRunner().invoke(app, ["view", str(store_path), "--out", str(out)])
    assert r.exit_code == 0, r.output
    return out


def test_static_copy(static_dir, store_path):
    html = (static_dir / "index.html").read_text()
    assert "<script src=" not in html and "<link" not in html and "https://" not in html  # nothing fetched
    index = _doc(static_dir / "data" / "index.js", "index")
    assert [e["id"] for e in index["episodes"]] == ["a-0", "a-1", "b-0", "c-0"]
    assert index["products"]["flow"] == ["coarse", "synthetic"]
    ep = _doc(static_dir / "data" / "ep" / "a-0.js", "ep/a-0")
    assert ep["num_frames"] == 12 and sorted(ep["flows"]) == ["coarse", "synthetic"]
    assert ep["flows"]["synthetic"]["field_of_frame"] == [*range(11), -1]
    segs = ep["skills"]["toks"]["segments"]
    assert [s["start"] for s in segs] == [0, 2, 4, 6, 8, 10] and segs[1]["codes"] == [2, 3]
    assert ep["skills"]["toks"]["decoder"] == "stored flow"  # no tokenizer checkpoint in this store
    assert _doc(static_dir / "data" / "ep" / "c-0.js", "ep/c-0")["actions"] is None
    store_frame = sofdata.open_store(store_path).episode("a-0").frames(5, 6)[0]
    page_frame = _decode((static_dir / "img" / "a-0" / "frame" / "5.jpg").read_bytes())
    assert np.abs(page_frame.astype(int) - store_frame).mean() < 4
    assert (static_dir / "img" / "a-0" / "flow" / "coarse" / "color" / "10.jpg").exists()
    assert not (static_dir / "img" / "a-1" / "flow" / "coarse").exists()
    assert len(list((static_dir / "img" / "b-0" / "plan" / "toks").glob("*.jpg"))) == 10


@pytest.fixture
def server(store_path):
    from sofdata.view.server import make_server

    srv = make_server(store_path, 0)
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    yield f"http://{srv.server_address[0]}:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()
    thread.join(5)


def _get(url: str) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as err:
        return err.code, err.read()


def test_server_answers_what_static_wrote(server, static_dir):
    assert server.startswith("http://127.0.0.1:")
    for rel in ("data/ep/b-0.js", "img/b-0/frame/7.jpg", "img/a-0/flow/coarse/arrows/3.jpg", "img/b-0/plan/toks/4.jpg"):
        status, body = _get(f"{server}/{rel}")
        assert status == 200 and body == (static_dir / rel).read_bytes(), rel
    for bad in ("img/zz/frame/0.jpg", "img/a-0/frame/99.jpg", "img/a-1/flow/coarse/color/0.jpg",
                "..%2F..%2Fetc%2Fpasswd", "img/a-0/../../zarr.json"):
        assert _get(f"{server}/{bad}")[0] == 404, bad


def _browser():
    if not CHROMIUM.exists() or shutil.which(str(CHROMIUM)) is None:
        pytest.skip("Debian's chromium is not installed (apt-get install chromium; scripts/setup.sh does)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")
    return sync_api.sync_playwright()


def _element_pixels(page, selector: str) -> np.ndarray:
    return _decode(page.locator(selector).screenshot())


@pytest.mark.parametrize("mode", ["static", "server"])
def test_page_in_headless_chromium(mode, static_dir, server, tmp_path):
    url = (static_dir / "index.html").as_uri() if mode == "static" else f"{server}/"
    errors: list[str] = []
    with _browser() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(url)
        page.wait_for_selector("body[data-ready='1']", timeout=15000)
        assert page.locator("#episodes tr").count() == 4
        page.click("#episodes tr[data-id='a-0']")
        page.wait_for_function("document.getElementById('ep-title').textContent === 'a-0'")
        wait_img = "s => { const i = document.querySelector(s); return i.complete && i.naturalWidth > 0; }"
        page.wait_for_function(wait_img, arg="#frame-img")
        first = _element_pixels(page, "#frame-img")

        page.eval_on_selector("#frame-slider", "e => { e.value = 9; e.dispatchEvent(new Event('input')); }")
        assert page.get_attribute("#frame-img", "src").endswith("img/a-0/frame/9.jpg")
        assert "t = 9 / 11" in page.text_content("#frame-label")
        page.wait_for_function(wait_img, arg="#frame-img")
        page.wait_for_timeout(100)
        assert np.abs(_element_pixels(page, "#frame-img").astype(int) - first).mean() > 3  # the picture moved

        page.wait_for_function(wait_img, arg="#flow-color")
        synthetic = _element_pixels(page, "#flow-color")
        assert page.input_value("#flow-select") == "coarse"  # first in name order
        page.select_option("#flow-select", "synthetic")
        assert "/flow/synthetic/color/9.jpg" in page.get_attribute("#flow-color", "src")
        assert "synthetic" in page.text_content("#flow-label")
        page.wait_for_function(wait_img, arg="#flow-color")
        page.wait_for_timeout(100)
        other = _element_pixels(page, "#flow-color")
        assert np.abs(other.astype(int) - synthetic).mean() > 3  # the panel shows the other version

        page.hover("#timeline .band[data-seg='2']")
        assert "codes [4, 5]" in page.text_content("#tooltip")
        page.wait_for_function(wait_img, arg="#tooltip img")
        page.click("#play")  # playback advances the slider, and stops again
        page.wait_for_function("document.getElementById('frame-slider').value !== '9'", timeout=5000)
        page.click("#play")
        assert page.text_content("#play") == "Play"
        page.hover("#timeline .band[data-seg='2']")
        shot = tmp_path / f"viewer-{mode}.png"
        page.screenshot(path=str(shot), full_page=True)
        browser.close()
    assert errors == []
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[1] == 1400
    colours = len(np.unique(img.reshape(-1, 3), axis=0))
    assert img.std() > 20 and colours > 500, (img.std(), colours)  # a rendered page, not a blank one


def test_plans_decoded_by_the_tokenizer(tmp_path):
    """With the skill version's tokenizer checkpoint present, hover plans are decoded from the codes."""
    sys.path.insert(0, str(Path(__file__).parents[1] / "skills"))
    from synthetic import pattern_store

    from sofdata.skills.model import preset
    from sofdata.skills.tokenize import run_tokenize
    from sofdata.skills.train import train_tokenizer
    from sofdata.view.render import StoreRenderer

    pattern_store(tmp_path / "s.zarr", episodes_per_pattern=1, t=12)
    train_tokenizer(tmp_path / "s.zarr", tmp_path / "tok", preset("tiny", horizon=8, batch=8), steps=2)
    version = run_tokenize(tmp_path / "s.zarr", tmp_path / "tok", stride=4).version
    renderer = StoreRenderer(sofdata.open_store(tmp_path / "s.zarr"))
    eid = renderer.ids[0]
    doc = _doc_text(renderer.get(f"data/ep/{eid}.js")[0], f"ep/{eid}")
    assert doc["skills"][version]["decoder"] == "tokenizer"
    assert [s["start"] for s in doc["skills"][version]["segments"]] == [0, 4, 8]
    body, ctype = renderer.get(f"img/{eid}/plan/{version}/1.jpg")
    assert ctype == "image/jpeg" and _decode(body).shape == (192, 192, 3)


def _doc_text(body: bytes, name: str) -> dict:
    prefix = f"SOF_DATA({json.dumps(name)}, "
    text = body.decode()
    assert text.startswith(prefix)
    return json.loads(text[len(prefix):].rstrip().removesuffix(");"))


def test_damaged_array_is_a_warning_not_a_crash(tmp_path, cli):
    build_store(tmp_path / "s.zarr")
    chunk = next(p for p in (tmp_path / "s.zarr" / "episodes" / "b-0" / "frames" / "c").rglob("*") if p.is_file())
    chunk.write_bytes(b"garbage" * 9)
    r = cli("view", tmp_path / "s.zarr", "--out", tmp_path / "site")
    assert "WARNING" in r.output and "img/b-0/frame/0.jpg" in r.output
    assert (tmp_path / "site" / "img" / "a-0" / "frame" / "0.jpg").exists()
    assert not (tmp_path / "site" / "img" / "b-0" / "frame" / "0.jpg").exists()
