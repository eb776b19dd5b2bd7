"""The page at / in a real browser: Debian's chromium (software WebGL) driven by selenium against
the real service (uvicorn subprocess, the shipped model).

Skipped only when chromium, chromium-driver or selenium is missing; .ci/run installs them.
Set SURFR_BROWSER_SCREENSHOTS=<folder> to keep a screenshot of each checked state.
"""
from __future__ import annotations

import os
import re
import shutil
import threading
from pathlib import Path

import httpx
import pytest
import trimesh

from api_support import ServiceProcess, free_port, ply_bytes, sphere_cloud, wait_until

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
try:
    from selenium import webdriver
    from selenium.common.exceptions import TimeoutException
    from selenium.webdriver.chrome.service import Service as DriverService
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait
except ImportError:  # the dev extra installs it
    webdriver = None

pytestmark = pytest.mark.skipif(
    not (CHROMIUM and CHROMEDRIVER and webdriver),
    reason="needs Debian's chromium and chromium-driver (apt-get install -y chromium "
           "chromium-driver) and selenium (pip install '.[dev]')")

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "example.ply"
MAX_UPLOAD_BYTES = 256 * 1024  # example.ply is 96 kB
WAIT_S = 180  # a mesh on two cores shared with a training job, software WebGL

# Counts the canvas pixels that differ from its top-left corner (the clear colour).
CANVAS_COVERAGE_JS = """
const canvas = document.querySelector('#viewer canvas');
const copy = document.createElement('canvas');
copy.width = canvas.width; copy.height = canvas.height;
const context = copy.getContext('2d');
context.drawImage(canvas, 0, 0);
const data = context.getImageData(0, 0, copy.width, copy.height).data;
const [r, g, b] = [data[0], data[1], data[2]];
let differ = 0;
for (let i = 0; i < data.length; i += 4) {
  if (Math.abs(data[i] - r) + Math.abs(data[i + 1] - g) + Math.abs(data[i + 2] - b) > 24) differ++;
}
return {share: differ / (data.length / 4), background: [r, g, b], width: copy.width};
"""

LOADED_URLS_JS = "return performance.getEntriesByType('resource').map(e => e.name);"

MESH_REQUESTS_JS = """
return performance.getEntriesByType('resource').map(e => e.name).filter(n => n.includes('/mesh?'));
"""


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    process = ServiceProcess({"SURFR_THREADS": "2", "SURFR_MAX_UPLOAD_BYTES": str(MAX_UPLOAD_BYTES)},
                             tmp_path_factory.mktemp("browser") / "service.log")
    try:
        yield process.wait_ready()
    finally:
        process.stop()


def new_driver():
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for argument in ("--headless=new", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                     "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1280,800"):
        options.add_argument(argument)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=DriverService(executable_path=CHROMEDRIVER), options=options)
    # --window-size includes the window frame; fix the page's viewport itself.
    driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride",
                           {"width": 1280, "height": 800, "deviceScaleFactor": 1, "mobile": False})
    return driver


@pytest.fixture
def browser():
    driver = new_driver()
    try:
        yield driver
    finally:
        driver.quit()


def screenshot(driver, name: str) -> None:
    folder = os.environ.get("SURFR_BROWSER_SCREENSHOTS")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        driver.save_screenshot(str(Path(folder) / f"{name}.png"))


def viewer(driver) -> dict[str, str]:
    return driver.execute_script("return {...document.querySelector('#viewer').dataset};")


def wait_for_mesh(driver, resolution: int) -> dict[str, str]:
    def meshed(d):
        data = viewer(d)
        if data.get("state") == "error":
            raise AssertionError(d.find_element(By.ID, "error").text)
        return data if data.get("state") == "mesh" and data.get("resolution") == str(resolution) \
            else False

    try:
        return WebDriverWait(driver, WAIT_S).until(meshed)
    except TimeoutException:
        raise AssertionError(f"no mesh at {resolution} within {WAIT_S} s: {viewer(driver)}, "
                             f"status {driver.find_element(By.ID, 'status').text!r}") from None


def wait_for_mesh_request(driver, count: int) -> dict[str, str]:
    """The viewer's data once its ``count``-th mesh request is drawn."""
    def drawn(d):
        data = viewer(d)
        if data.get("state") == "error":
            raise AssertionError(d.find_element(By.ID, "error").text)
        return data if data.get("state") == "mesh" and data["meshRequests"] == str(count) else False

    return WebDriverWait(driver, WAIT_S).until(drawn)


def severe_console_entries(driver) -> list[str]:
    return [entry["message"] for entry in driver.get_log("browser") if entry["level"] == "SEVERE"]


def click(driver, element_id: str) -> None:
    driver.find_element(By.ID, element_id).click()


def test_upload_shows_mesh_and_slider_remeshes(service, browser):
    browser.get(f"{service.url}/?resolution=48")
    browser.find_element(By.ID, "file-input").send_keys(str(EXAMPLE))
    first = wait_for_mesh(browser, 48)
    faces_48 = int(first["faces"])
    assert faces_48 > 100
    assert "miss" in browser.find_element(By.ID, "cloud-cache").text  # a fresh service encodes it
    assert browser.find_element(By.ID, "cloud-points").text == "8,000"
    assert browser.find_elements(By.CSS_SELECTOR, "#timings tbody tr"), "no Server-Timing shown"
    screenshot(browser, "mesh-with-points")

    click(browser, "show-points")  # measure the mesh alone, not the orange points
    coverage = browser.execute_script(CANVAS_COVERAGE_JS)
    assert coverage["width"] > 300
    assert coverage["share"] >= 0.02, coverage
    click(browser, "show-mesh")  # nothing drawn: the same measure must drop to ~0
    assert browser.execute_script(CANVAS_COVERAGE_JS)["share"] < 0.005
    click(browser, "show-mesh")
    click(browser, "show-wireframe")
    screenshot(browser, "mesh-wireframe")
    click(browser, "show-wireframe")
    click(browser, "show-points")

    browser.execute_script("""
        const slider = document.querySelector('#resolution');
        slider.value = '80';
        slider.dispatchEvent(new Event('input'));
        slider.dispatchEvent(new Event('change'));""")
    second = wait_for_mesh(browser, 80)
    assert second["meshRequests"] == "2"
    assert int(second["faces"]) != faces_48
    requests = browser.execute_script(MESH_REQUESTS_JS)
    assert [url for url in requests if "resolution=48" in url]
    assert [url for url in requests if "resolution=80" in url]
    assert f"resolution=80" in browser.current_url and "cloud=" in browser.current_url
    screenshot(browser, "mesh-80")

    browser.execute_script("""
        const select = document.querySelector('#ensemble');
        select.value = '2';
        select.dispatchEvent(new Event('change'));""")
    ensembled = wait_for_mesh_request(browser, 3)
    assert ensembled["ensemble"] == "2" and ensembled["resolution"] == "80"
    ensemble_requests = [url for url in browser.execute_script(MESH_REQUESTS_JS)
                         if "ensemble=2" in url]
    assert ensemble_requests and "resolution=80" in ensemble_requests[-1]
    assert "ensemble=2" in browser.current_url
    assert int(ensembled["faces"]) != int(second["faces"])
    assert "decoder queries" in browser.find_element(By.ID, "mesh-queries").text

    click(browser, "region-apply")  # the default box: the central half of the cloud
    region = wait_for_mesh_request(browser, 4)
    region_requests = [url for url in browser.execute_script(MESH_REQUESTS_JS) if "region=" in url]
    assert region_requests and "resolution=80" in region_requests[-1]
    assert int(region["faces"]) != int(second["faces"])
    screenshot(browser, "region")
    assert severe_console_entries(browser) == []
    loaded = browser.execute_script(LOADED_URLS_JS)
    assert loaded and all(url.startswith(f"{service.url}/") for url in loaded), loaded


def test_docs_render_from_the_package(service, browser):
    browser.get(f"{service.url}/docs")
    operations = WebDriverWait(browser, 60).until(
        lambda d: d.find_elements(By.CSS_SELECTOR, ".opblock-summary-path"))
    paths = {element.text.replace("\u200b", "") for element in operations}
    assert {"/v1/clouds", "/v1/clouds/{cloud_id}/mesh"} <= paths
    loaded = browser.execute_script(LOADED_URLS_JS)
    assert loaded and all(url.startswith(f"{service.url}/") for url in loaded), loaded
    assert severe_console_entries(browser) == []


def test_download_buttons_save_the_mesh_shown(service, browser, tmp_path):
    browser.execute_cdp_cmd("Browser.setDownloadBehavior",
                            {"behavior": "allow", "downloadPath": str(tmp_path)})
    browser.get(f"{service.url}/?resolution=40")
    browser.find_element(By.ID, "file-input").send_keys(str(EXAMPLE))
    faces = int(wait_for_mesh(browser, 40)["faces"])
    # nothing in the panel is wider than it (a horizontal scrollbar covered its last row)
    assert browser.execute_script(
        "const p = document.getElementById('panel'); return p.scrollWidth <= p.clientWidth")
    for fmt in ("stl", "ply"):
        browser.find_element(By.CSS_SELECTOR, f"#downloads button[data-format={fmt}]").click()
        wait_until(lambda: any(p.suffix == f".{fmt}" for p in tmp_path.iterdir()), WAIT_S,
                   f"the {fmt} download")
        [saved] = [p for p in tmp_path.iterdir() if p.suffix == f".{fmt}"]
        mesh = trimesh.load(saved, file_type=fmt, process=False)
        assert len(mesh.faces) == faces, fmt
    assert severe_console_entries(browser) == []


def test_deep_link_opens_a_cloud_the_service_holds(service, browser):
    created = httpx.post(f"{service.url}/v1/clouds",
                         files={"file": ("example.ply", EXAMPLE.read_bytes())}, timeout=WAIT_S)
    assert created.status_code == 201, created.text
    cloud_id = created.json()["id"]
    browser.get(f"{service.url}/?cloud={cloud_id}&resolution=64")
    data = wait_for_mesh(browser, 64)
    assert int(data["faces"]) > 100
    assert browser.find_element(By.ID, "cloud-id").get_attribute("title") == cloud_id
    assert "hit" in browser.find_element(By.ID, "cloud-cache").text
    assert browser.find_element(By.ID, "resolution-value").text == "64"
    # The decoder-queries header, where this service sends it, is shown.
    headers = httpx.get(f"{service.url}/v1/clouds/{cloud_id}/mesh?resolution=64",
                        timeout=WAIT_S).headers
    queries = browser.find_element(By.ID, "mesh-queries")
    if "X-Decoder-Queries" in headers:
        assert re.fullmatch(r"decoder queries: [\d,]+", queries.text), queries.text
    else:
        assert not queries.is_displayed()
    # A link with a quality setting opens with it: the ensemble's mesh, from the same cloud.
    browser.get(f"{service.url}/?cloud={cloud_id}&resolution=64&ensemble=4")
    data = wait_for_mesh(browser, 64)
    assert data["ensemble"] == "4"
    assert browser.find_element(By.ID, "ensemble").get_attribute("value") == "4"
    assert [url for url in browser.execute_script(MESH_REQUESTS_JS) if "ensemble=4" in url]
    assert severe_console_entries(browser) == []


@pytest.fixture(scope="module")
def scene_service(tmp_path_factory):
    """A service that takes a scene-sized upload."""
    process = ServiceProcess({"SURFR_THREADS": "2"},
                             tmp_path_factory.mktemp("browser-scene") / "service.log")
    try:
        yield process.wait_ready()
    finally:
        process.stop()


def test_a_scene_is_shown_z_up_and_the_link_keeps_the_choice(scene_service, browser):
    """A tiled ground opens Z-up (the orbit turns about Z) at a multiple of 8; the Up choice
    goes into the link and a link with it opens that way."""
    from test_tiles import scanned_ground

    from api_support import npy_bytes

    service = scene_service
    created = httpx.post(f"{service.url}/v1/clouds?format=npy",
                         content=npy_bytes(scanned_ground(70_000)), timeout=WAIT_S)
    assert created.status_code == 201, created.text
    assert created.json()["tiles"]
    cloud_id = created.json()["id"]
    browser.get(f"{service.url}/?cloud={cloud_id}&resolution=44")
    data = wait_for_mesh(browser, 48)  # snapped to a multiple of 8 for tiles
    assert data["up"] == "z" and int(data["faces"]) > 100
    voxel = float(browser.find_element(By.ID, "voxel-size").text.split()[-1])
    assert voxel == pytest.approx(created.json()["tiles"]["span_side"] / 48, rel=0.01)
    browser.get(f"{service.url}/?cloud={cloud_id}&resolution=48&up=y")
    data = wait_for_mesh(browser, 48)
    assert data["up"] == "y"
    assert browser.find_element(By.ID, "up-axis").get_attribute("value") == "y"
    assert "up=y" in browser.current_url
    assert severe_console_entries(browser) == []


def test_a_coloured_survey_runs_as_a_job_with_progress_and_its_link_reopens(scene_service,
                                                                           browser, tmp_path):
    """A LAZ with RGB dropped on the page goes to POST /v1/jobs: the page shows the job's stages
    and tiles, then the mesh in the scan's colours; the link names the job, and opening it in
    a fresh page draws the same mesh."""
    import numpy as np

    from test_survey_io import las_bytes
    from test_tiles import scanned_ground

    ground = scanned_ground(70_000) + [512000.0, 4210000.0, 80.0]  # UTM-sized coordinates
    colours = np.zeros((len(ground), 3), dtype=np.uint16)
    colours[:, 1] = 40000  # green
    survey = tmp_path / "yard.laz"
    survey.write_bytes(las_bytes(ground, colours, compress=True))
    browser.get(f"{scene_service.url}/?resolution=48")
    browser.find_element(By.ID, "file-input").send_keys(str(survey))
    seen = set()

    def done(d):
        data = viewer(d)
        if data.get("state") == "error":
            raise AssertionError(d.find_element(By.ID, "error").text)
        seen.add(d.find_element(By.ID, "job-progress").text)
        return data if data.get("state") == "mesh" else False

    data = WebDriverWait(browser, WAIT_S).until(done)
    assert data["job"] and data["jobState"] == "finished" and data["coloured"] == "true"
    assert "meshing" in data["jobStages"].split(",")
    assert any("tiles" in text for text in seen), seen  # tiles done / total while it ran
    assert f"job={data['job']}" in browser.current_url
    faces = int(data["faces"])
    assert faces > 1000
    screenshot(browser, "survey-job")
    browser.get(browser.current_url)  # leave, and come back with the link
    again = WebDriverWait(browser, WAIT_S).until(done)
    assert again["job"] == data["job"] and int(again["faces"]) == faces
    assert severe_console_entries(browser) == []


REFUSED_UPLOADS = {
    "txt": ("notes.txt", lambda: b"not a point cloud\n", 415),
    "too-few-points": ("five.ply", lambda: ply_bytes(sphere_cloud(5), ascii=True), 422),
    "too-large": ("big.ply", lambda: ply_bytes(sphere_cloud(MAX_UPLOAD_BYTES // 12 + 100)), 413),
}


@pytest.mark.parametrize("case", list(REFUSED_UPLOADS))
def test_refused_upload_shows_the_api_message(service, browser, tmp_path, case):
    name, content, status = REFUSED_UPLOADS[case]
    refused = tmp_path / name
    refused.write_bytes(content())
    expected = httpx.post(f"{service.url}/v1/clouds",
                          files={"file": (name, refused.read_bytes())}).json()
    assert expected["status"] == status
    browser.get(f"{service.url}/")
    browser.find_element(By.ID, "file-input").send_keys(str(refused))
    WebDriverWait(browser, 30).until(lambda d: viewer(d).get("state") == "error")
    error = browser.find_element(By.ID, "error").text
    assert error.startswith(f"{status} {expected['error']}: ")
    # The same message the API gives (a 413 names the body's size, and form boundaries differ).
    assert re.sub(r"\d+", "N", expected["message"]) in re.sub(r"\d+", "N", error)
    assert browser.find_element(By.ID, "resolution").get_attribute("disabled")
    screenshot(browser, f"refused-{case}")
    # The one console error is the refused request itself.
    entries = severe_console_entries(browser)
    assert entries and all(f"status of {status}" in entry for entry in entries)


class KeyRequired:
    """ASGI wrapper answering 401 to /v1 calls without X-API-Key: <key> (the page's side of the
    API-key contract; the service's own key checking is tested with the service)."""

    def __init__(self, app, key: str):
        self.app, self.key, self.keys_seen = app, key, []

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and scope["path"].startswith("/v1/"):
            headers = dict(scope["headers"])
            sent = headers.get(b"x-api-key", b"").decode()
            self.keys_seen.append(sent)
            if sent != self.key:
                body = (b'{"status": 401, "error": "unauthorized", '
                        b'"message": "send an API key as X-API-Key"}')
                await send({"type": "http.response.start", "status": 401,
                            "headers": [(b"content-type", b"application/json")]})
                await send({"type": "http.response.body", "body": body})
                return
        await self.app(scope, receive, send)


@pytest.fixture
def keyed_service():
    import uvicorn

    from surfr.api.app import create_app
    from surfr.api.settings import Settings

    app = KeyRequired(create_app(Settings(threads=2)), key="s3cret")
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    wait_until(lambda: server.started, 120, "the keyed service")
    try:
        yield app, f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=30)


def test_page_asks_for_the_api_key_on_401_and_sends_it(keyed_service, browser):
    app, url = keyed_service
    browser.get(f"{url}/?resolution=40")
    browser.find_element(By.ID, "file-input").send_keys(str(EXAMPLE))
    WebDriverWait(browser, 30).until(
        lambda d: d.find_element(By.ID, "api-key-dialog").get_attribute("open") is not None)
    browser.find_element(By.ID, "api-key-input").send_keys("s3cret")
    browser.find_element(By.CSS_SELECTOR, "#api-key-dialog button[value=save]").click()
    wait_for_mesh(browser, 40)
    assert browser.execute_script("return localStorage.getItem('surfr.apiKey')") == "s3cret"
    assert app.keys_seen[0] == "" and app.keys_seen[-1] == "s3cret"

    # A reload keeps the key: every call sends it, no dialog.
    cloud_url = browser.current_url
    seen_before = len(app.keys_seen)
    browser.get(cloud_url)
    wait_for_mesh(browser, 40)
    assert app.keys_seen[seen_before:] and set(app.keys_seen[seen_before:]) == {"s3cret"}
    assert browser.find_element(By.ID, "api-key-dialog").get_attribute("open") is None
    assert browser.find_element(By.ID, "api-key-state").is_displayed()


def service_checks_keys() -> bool:
    from surfr.api.settings import Settings

    return "api_keys" in Settings.model_fields


@pytest.mark.skipif(not service_checks_keys(), reason="this tree's service has no SURFR_API_KEYS")
def test_page_works_with_the_services_own_api_keys(browser, tmp_path):
    keyed = ServiceProcess({"SURFR_THREADS": "2", "SURFR_API_KEYS": "k-one,k-two"},
                           tmp_path / "service.log").wait_ready()
    try:
        assert httpx.get(f"{keyed.url}/v1/clouds/{'0' * 64}").status_code == 401
        assert httpx.get(f"{keyed.url}/").status_code == 200  # the page itself needs no key
        browser.get(f"{keyed.url}/?resolution=40")
        browser.find_element(By.ID, "file-input").send_keys(str(EXAMPLE))
        WebDriverWait(browser, 30).until(
            lambda d: d.find_element(By.ID, "api-key-dialog").get_attribute("open") is not None)
        browser.find_element(By.ID, "api-key-input").send_keys("k-two")
        browser.find_element(By.CSS_SELECTOR, "#api-key-dialog button[value=save]").click()
        wait_for_mesh(browser, 40)
        assert browser.execute_script("return localStorage.getItem('surfr.apiKey')") == "k-two"
    finally:
        keyed.stop()
