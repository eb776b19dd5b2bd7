"""The web page and /docs without a browser: what they reference is served from the package, no
external host is named, the ES module graph resolves to vendored files, and the files ship."""
from __future__ import annotations

import re
import tomllib
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import urljoin, urlparse

import pytest
from fastapi.testclient import TestClient

from surfr.api.app import create_app
from surfr.api.routers.web import STATIC_PATH, WEB_DIR
from surfr.api.settings import Settings

REPO = Path(__file__).resolve().parents[1]
PAGE_MODULES = ("app.js", "api.js", "clouds.js", "viewer.js")
IMPORT = re.compile(r"""(?:^|[;\s])(?:import|export)\s[^'"]*?from\s*['"]([^'"]+)['"]""", re.MULTILINE)


class References(HTMLParser):
    """The src/href attributes of a page and the JSON of its import map."""

    def __init__(self):
        super().__init__()
        self.urls: list[str] = []
        self.import_map = ""
        self._in_import_map = False

    def handle_starttag(self, tag, attrs):
        attributes = dict(attrs)
        self.urls += [attributes[name] for name in ("src", "href") if attributes.get(name)]
        self._in_import_map = tag == "script" and attributes.get("type") == "importmap"

    def handle_data(self, data):
        if self._in_import_map:
            self.import_map += data

    def handle_endtag(self, tag):
        self._in_import_map = False


def references(html: str) -> References:
    parser = References()
    parser.feed(html)
    return parser


@pytest.fixture(scope="module")
def client():
    # No lifespan: the page and the docs need neither the engine nor the cache.
    return TestClient(create_app(Settings()))


def test_page_is_served_at_root_and_with_deep_link_params(client):
    for path in ("/", "/?cloud=" + "a" * 64 + "&resolution=64"):
        response = client.get(path)
        assert response.status_code == 200
        assert response.headers["content-type"].startswith("text/html")
        assert 'id="file-input"' in response.text and 'id="resolution"' in response.text


def test_every_page_reference_is_local_and_served(client):
    page = references(client.get("/").text)
    assert page.urls, "the page references no assets"
    for url in page.urls:
        if url == "docs":
            continue
        assert not urlparse(url).netloc and not url.startswith("//"), url
        response = client.get(urljoin("/", url))
        assert response.status_code == 200, url
        assert len(response.content) > 0, url


def test_module_graph_resolves_to_vendored_files(client):
    """Follow every import from app.js through the import map: each file is served."""
    import json

    imports = json.loads(references(client.get("/").text).import_map)["imports"]
    assert set(imports) == {"three", "three/addons/"}

    def resolve(specifier: str, importer: str) -> str:
        if specifier.startswith((".", "/")):
            return urljoin(importer, specifier)
        for prefix, target in imports.items():
            if specifier == prefix or (prefix.endswith("/") and specifier.startswith(prefix)):
                return urljoin("/", target + specifier[len(prefix):])
        raise AssertionError(f"{importer} imports {specifier!r}, which the import map lacks")

    seen, pending = set(), [f"{STATIC_PATH}/app.js"]
    while pending:
        url = pending.pop()
        if url in seen:
            continue
        seen.add(url)
        response = client.get(url)
        assert response.status_code == 200, url
        assert "javascript" in response.headers["content-type"], url
        pending += [resolve(spec, url) for spec in IMPORT.findall(response.text)]
    expected = {f"{STATIC_PATH}/{name}" for name in PAGE_MODULES} | {
        f"{STATIC_PATH}/vendor/three/build/three.module.js",
        f"{STATIC_PATH}/vendor/three/build/three.core.js",
        f"{STATIC_PATH}/vendor/three/examples/jsm/controls/OrbitControls.js",
        f"{STATIC_PATH}/vendor/three/examples/jsm/loaders/GLTFLoader.js"}
    assert expected <= seen


def test_page_scripts_name_no_external_host():
    for name in ("index.html", "style.css", *PAGE_MODULES):
        text = (WEB_DIR / name).read_text()
        assert not re.search(r"https?://", text), f"{name} names an external URL"


def test_docs_use_packaged_swagger_ui_and_no_external_host(client):
    response = client.get("/docs")
    assert response.status_code == 200
    assert not re.search(r"https?://|//cdn", response.text), "/docs references an external host"
    page = references(response.text)
    assert f"{STATIC_PATH}/vendor/swagger-ui/swagger-ui-bundle.js" in page.urls
    assert f"{STATIC_PATH}/vendor/swagger-ui/swagger-ui.css" in page.urls
    for url in page.urls:
        assert client.get(url).status_code == 200, url
    assert "'/openapi.json'" in response.text
    assert client.get("/openapi.json").status_code == 200
    assert client.get("/redoc").status_code == 404  # ReDoc only loads from a CDN: not offered


def test_docs_and_page_honour_the_root_path():
    with TestClient(create_app(Settings()), root_path="/surfr") as prefixed:
        docs = prefixed.get("/docs").text
    assert "/surfr/web/vendor/swagger-ui/swagger-ui-bundle.js" in docs
    assert "'/surfr/openapi.json'" in docs


def test_static_files_do_not_escape_the_web_folder(client):
    assert client.get(f"{STATIC_PATH}/../routers/web.py").status_code == 404
    assert client.get(f"{STATIC_PATH}/%2e%2e/routers/web.py").status_code == 404


def test_vendored_versions_and_licences():
    notes = (WEB_DIR / "vendor" / "README.md").read_text()
    three_version = re.search(r"\| three \| (\d+)\.(\d+)\.(\d+) \|", notes)
    assert three_version, "vendor/README.md pins no three version"
    core = (WEB_DIR / "vendor/three/build/three.core.js").read_text()
    assert f"const REVISION = '{three_version.group(2)}'" in core
    assert "MIT License" in (WEB_DIR / "vendor/three/LICENSE").read_text()
    swagger_version = re.search(r"\| swagger-ui-dist \| ([\d.]+) \|", notes)
    assert swagger_version and swagger_version.group(1) in (
        WEB_DIR / "vendor/swagger-ui/swagger-ui-bundle.js").read_text()
    assert "Apache License" in (WEB_DIR / "vendor/swagger-ui/LICENSE").read_text()


def test_package_data_ships_every_web_file():
    """pyproject's package-data globs for surfr.api cover every file of the checkout's web
    folder (the tests may import an installed copy, which holds only what the globs ship)."""
    config = tomllib.loads((REPO / "pyproject.toml").read_text())
    patterns = config["tool"]["setuptools"]["package-data"]["surfr.api"]
    package = REPO / "service" / "api"
    shipped = {path for pattern in patterns for path in package.glob(pattern) if path.is_file()}
    files = {path for path in (package / "web").rglob("*") if path.is_file()}
    assert files and files <= shipped, sorted(str(p) for p in files - shipped)
