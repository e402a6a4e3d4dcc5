"""The web page in a real headless Chromium (Debian's chromium and chromium-driver, driven by
Selenium): a generated pair uploaded, matched, its preview shown and its bundle downloadable;
errors from problem+json shown as a person wants them. Screenshots are saved as artefacts
(``DEEPSIM_ARTEFACTS``, default ``out/artefacts``)."""

import io
import os
import shutil
import zipfile
from pathlib import Path

import httpx
import imagecodecs
import pytest

from benchmarks.server_process import Server
from service.synthetic import random_dot_scene

webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is in the dev extra")
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
KEY = "page-test-key"
ARTEFACTS = Path(os.environ.get("DEEPSIM_ARTEFACTS", ROOT / "out" / "artefacts"))


def _browser_paths() -> tuple[str, str]:
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if not (chromium and driver):
        message = "Chromium and chromedriver are needed (apt-get install chromium chromium-driver; .ci/run does it)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    return chromium, driver


@pytest.fixture(scope="module")
def browser():
    chromium, driver = _browser_paths()
    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1400,1200"):
        options.add_argument(arg)
    b = webdriver.Chrome(options=options, service=webdriver.ChromeService(executable_path=driver))
    b.set_page_load_timeout(60)
    yield b
    b.quit()


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    root = tmp_path_factory.mktemp("page")
    left, right = random_dot_scene(160, seed=3).as_uint(8)
    imagecodecs.imwrite(str(root / "left.png"), left)
    imagecodecs.imwrite(str(root / "right.png"), right)
    srv = Server(root / "data", api_key=KEY).start()
    srv.files = root
    yield srv
    srv.stop()


def _open(browser, site, key: str | None = KEY):
    browser.get(site.url + "/")
    browser.execute_script("localStorage.clear()")
    browser.get(site.url + "/ui")
    WebDriverWait(browser, 30).until(lambda b: b.find_element(By.ID, "version").text.startswith("version"))
    field = browser.find_element(By.ID, "api_key")
    field.clear()
    if key:
        field.send_keys(key)
        browser.execute_script("document.getElementById('api_key').dispatchEvent(new Event('change'))")
    return browser


def _fill(browser, site, disp_min: str, disp_max: str) -> None:
    browser.find_element(By.ID, "left").send_keys(str(site.files / "left.png"))
    browser.find_element(By.ID, "right").send_keys(str(site.files / "right.png"))
    for name, value in (("disp_min", disp_min), ("disp_max", disp_max)):
        el = browser.find_element(By.ID, name)
        el.clear()
        el.send_keys(value)


def _screenshot(browser, name: str) -> None:
    ARTEFACTS.mkdir(parents=True, exist_ok=True)
    browser.find_element(By.TAG_NAME, "body").screenshot(str(ARTEFACTS / name))


def test_upload_match_preview_and_download(browser, site):
    b = _open(browser, site)
    WebDriverWait(b, 30).until(lambda b: "msaff" in b.find_element(By.ID, "model").text)
    _fill(b, site, "-20", "20")
    b.execute_script(
        "document.getElementById('model').value = 'ncc'; "
        "document.getElementById('model').dispatchEvent(new Event('change'))"
    )
    b.find_element(By.ID, "submit").click()
    WebDriverWait(b, 180).until(lambda b: b.find_element(By.ID, "job-status").text in ("successful", "failed"))
    assert b.find_element(By.ID, "job-status").text == "successful", b.find_element(By.ID, "job-stage").text
    assert b.find_element(By.ID, "error").get_attribute("hidden") is not None
    WebDriverWait(b, 30).until(
        lambda b: b.execute_script("const i = document.getElementById('preview'); return i.complete && i.naturalWidth")
    )
    assert b.execute_script("return document.getElementById('preview').naturalWidth") > 160
    href = b.find_element(By.ID, "download").get_attribute("href")
    job_id = b.find_element(By.ID, "job-id").text
    assert href.endswith(f"/v1/jobs/{job_id}/results/bundle.zip")
    r = httpx.get(href, headers={"X-API-Key": KEY}, timeout=30)
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    names = zipfile.ZipFile(io.BytesIO(r.content)).namelist()
    assert {"disparity.tif", "metadata.json", "preview.png"} <= set(names)
    WebDriverWait(b, 30).until(lambda b: job_id in b.find_element(By.ID, "recent").text)
    assert "successful" in b.find_element(By.ID, "recent").text
    _screenshot(b, "page.png")


def test_bad_range_shows_the_422_message(browser, site):
    b = _open(browser, site)
    _fill(b, site, "30", "5")
    b.find_element(By.ID, "submit").click()
    WebDriverWait(b, 30).until(lambda b: b.find_element(By.ID, "error").is_displayed())
    text = b.find_element(By.ID, "error").text
    assert "Unprocessable content" in text and "inverted disparity range" in text, text
    assert "Smallest disparity (px)" in text, "the field is named as the page labels it"
    assert b.find_element(By.ID, "disp_min").get_attribute("aria-invalid") == "true"
    assert b.find_element(By.ID, "job").get_attribute("hidden") is not None, "no job was made"
    _screenshot(b, "page-error.png")


def test_missing_api_key_says_so(browser, site):
    b = _open(browser, site, key=None)
    _fill(b, site, "-20", "20")
    b.find_element(By.ID, "submit").click()
    WebDriverWait(b, 30).until(lambda b: b.find_element(By.ID, "error").is_displayed())
    assert "needs an API key" in b.find_element(By.ID, "error").text
    assert b.find_element(By.ID, "api_key").get_attribute("aria-invalid") == "true"
