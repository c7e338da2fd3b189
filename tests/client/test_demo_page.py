"""The demo page in a real headless Chromium (Debian's chromium + chromium-driver, driven by
Selenium) against a real service: choose or drop a synthetic test_unseen scene, submit,
and check on the canvas's pixels that the answer's rectangles are drawn where its corners
say. ``LLGD_WRITE_DOCS=1`` also saves the screenshot as docs/demo.png."""

from __future__ import annotations

import base64
import hashlib
import json
import os
import shutil
from pathlib import Path

import httpx
import pytest

from llgd_client import GraspClient

ROOT = Path(__file__).parents[2]
CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--window-size=1280,900"]
SEED, STEPS, NUM_GRASPS = 3, 3, 3
JAW, OPENING = (230, 40, 40), (40, 120, 255)  # demo.js's colours

# Run in the page: the drawn canvas against the same picture painted clean, and the colours
# found around each edge's midpoint of every drawn grasp.
CANVAS_CHECK = """
const s = window.llgdDemo, canvas = document.getElementById('canvas');
const drawn = canvas.getContext('2d').getImageData(0, 0, canvas.width, canvas.height).data;
const clean = document.createElement('canvas');
clean.width = canvas.width; clean.height = canvas.height;
const cctx = clean.getContext('2d');
cctx.imageSmoothingEnabled = false;
cctx.drawImage(s.image, 0, 0, clean.width, clean.height);
const plain = cctx.getImageData(0, 0, clean.width, clean.height).data;
let changed = 0;
for (let i = 0; i < drawn.length; i += 4) {
  if (Math.abs(drawn[i] - plain[i]) + Math.abs(drawn[i + 1] - plain[i + 1]) + Math.abs(drawn[i + 2] - plain[i + 2]) > 30) changed++;
}
function near(x, y, rgb) {  // any pixel within 1 px of (x, y) within 12 of rgb in every channel
  for (let dy = -1; dy <= 1; dy++) for (let dx = -1; dx <= 1; dx++) {
    const i = 4 * ((Math.floor(y) + dy) * canvas.width + Math.floor(x) + dx);
    if ([0, 1, 2].every((c) => Math.abs(drawn[i + c] - rgb[c]) <= 12)) return true;
  }
  return false;
}
const k = s.scale, best = s.answer.grasps[0];
const p = best.corners.map(([x, y]) => [(x + 0.5) * k, (y + 0.5) * k]);
const mid = (a, b) => [(p[a][0] + p[b][0]) / 2, (p[a][1] + p[b][1]) / 2];
return {changed, scale: k, width: canvas.width, drawnAttr: canvas.dataset.graspsDrawn,
        jaws: [mid(1, 2), mid(3, 0)].map(([x, y]) => near(x, y, arguments[0])),
        openings: [mid(0, 1), mid(2, 3)].map(([x, y]) => near(x, y, arguments[1]))};
"""


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    assert CHROMIUM.exists() and CHROMEDRIVER.exists(), \
        "needs Debian's chromium and chromium-driver: apt-get install -y chromium chromium-driver (make test does)"
    options = Options()
    options.binary_location = str(CHROMIUM)
    for flag in FLAGS + [f"--user-data-dir={tmp_path_factory.mktemp('chromium-profile')}"]:
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
    driver.set_page_load_timeout(60)
    yield driver
    driver.quit()


# The page is open when the demo's own document has loaded and its script has run. Waited
# for, not read once: `driver.get` can hand back control while the new document is still
# being parsed (its title empty for a moment; the suite on 2 workers met it), so the title
# is asserted only once the document that carries it is complete.
PAGE_OPEN = ("return document.readyState === 'complete' && document.title === 'LLGD grasp demo'"
             " && window.llgdDemo !== undefined")


def open_page(driver, url: str) -> None:
    from selenium.common.exceptions import TimeoutException

    driver.get(url + "/")
    try:
        wait(driver, PAGE_OPEN)
    except TimeoutException:  # say what is there instead (a 401 body, an error page)
        raise AssertionError(f"the demo page did not open at {url}/: title {driver.title!r}, "
                             f"text {driver.execute_script('return document.body && document.body.innerText')!r:.300}") from None
    assert driver.title == "LLGD grasp demo"


def wait(driver, script: str, timeout: float = 60.0):
    from selenium.webdriver.support.ui import WebDriverWait

    return WebDriverWait(driver, timeout, poll_frequency=0.1).until(lambda d: d.execute_script(script))


def fill(driver, prompt: str, key: str = "") -> None:
    from selenium.webdriver.common.by import By

    for element_id, value in (("prompt", prompt), ("steps", STEPS), ("num-grasps", NUM_GRASPS), ("seed", SEED),
                              ("api-key", key)):
        field = driver.find_element(By.ID, element_id)
        field.clear()
        if value != "":
            field.send_keys(str(value))


def submit_and_wait(driver) -> None:
    from selenium.webdriver.common.by import By

    driver.execute_script("window.llgdDemo.answer = null; window.llgdDemo.error = null;")
    driver.find_element(By.ID, "submit").click()
    wait(driver, "return window.llgdDemo.answer !== null || window.llgdDemo.error !== null")


def drop_file(driver, path: Path) -> None:
    """Drop ``path`` on the drop zone as a user dragging a file from the desktop does."""
    driver.execute_script("""
        const bytes = Uint8Array.from(atob(arguments[0]), (c) => c.charCodeAt(0));
        const transfer = new DataTransfer();
        transfer.items.add(new File([bytes], arguments[1], {type: 'image/png'}));
        document.getElementById('drop').dispatchEvent(new DragEvent('drop', {dataTransfer: transfer, bubbles: true, cancelable: true}));
    """, base64.b64encode(path.read_bytes()).decode(), path.name)


def assert_drawn(driver, expected) -> dict:
    state = driver.execute_script("return {answer: window.llgdDemo.answer, drawn: window.llgdDemo.drawn};")
    assert state["answer"] is not None, driver.execute_script("return document.getElementById('status').textContent")
    # The page sent the form right: its answer is the SDK's for the same image, prompt, steps and seed.
    assert state["answer"]["grasps"] == expected.raw["grasps"]
    assert state["drawn"] == len(expected.grasps) >= 1
    check = driver.execute_script(CANVAS_CHECK, list(JAW), list(OPENING))
    assert check["drawnAttr"] == str(len(expected.grasps))
    assert check["scale"] == 3 and check["width"] == 224 * 3  # small pictures are enlarged, as draw() does
    assert check["jaws"] == [True, True] and check["openings"] == [True, True], check
    assert check["changed"] > 300, check  # lines, not a stray pixel
    return check


def test_the_page_draws_the_answers_rectangles(server, browser, scene, tmp_path):
    from selenium.webdriver.common.by import By

    with GraspClient(server) as client:
        expected = client.grasp(scene.path, scene.prompt, steps=STEPS, num_grasps=NUM_GRASPS, seed=SEED)
    open_page(browser, server)
    assert browser.find_element(By.ID, "submit").get_attribute("disabled") is not None  # no image yet
    browser.find_element(By.ID, "image").send_keys(str(scene.path))
    wait(browser, "return !document.getElementById('submit').disabled")
    assert browser.execute_script("return window.llgdDemo.drawn") == 0
    fill(browser, scene.prompt)
    submit_and_wait(browser)
    assert_drawn(browser, expected)
    timings = browser.find_elements(By.CSS_SELECTOR, "#timings tbody tr")
    assert [row.text.split()[0] for row in timings] == ["decode", "preprocess", "encode", "denoise", "total"]
    status = browser.find_element(By.ID, "status").text
    assert f"seed {SEED}" in status and "ms on the server" in status
    shot = tmp_path / "demo.png"
    assert browser.save_screenshot(str(shot)) and shot.stat().st_size > 10_000
    if os.environ.get("LLGD_WRITE_DOCS") == "1":  # and its record, which tests/test_docs.py checks
        shutil.copyfile(shot, ROOT / "docs" / "demo.png")
        records = json.loads((ROOT / "docs" / "pictures.json").read_text())
        sha256 = lambda path: hashlib.sha256(path.read_bytes()).hexdigest()  # noqa: E731
        records["demo.png"] |= {"sha256": sha256(shot), "model_sha256": sha256(ROOT / records["demo.png"]["model"])}
        (ROOT / "docs" / "pictures.json").write_text(json.dumps(records, indent=2, sort_keys=True) + "\n")


def test_a_bad_answer_draws_nothing_and_says_why(server, browser, scene):
    open_page(browser, server)
    browser.find_element("id", "image").send_keys(str(scene.path))
    wait(browser, "return !document.getElementById('submit').disabled")
    fill(browser, "   ")  # whitespace only: the service refuses it (422), the browser lets it through
    browser.execute_script("document.getElementById('prompt').required = false;")
    submit_and_wait(browser)
    error = browser.execute_script("return window.llgdDemo.error")
    assert error["code"] == "invalid_field"
    assert browser.execute_script("return window.llgdDemo.drawn") == 0
    assert "invalid_field" in browser.find_element("id", "status").text


def test_with_a_key_the_page_needs_it_and_its_key_field_sends_it(keyed_server, api_key, browser, scene):
    for path in ("/", "/static/demo.js"):
        assert httpx.get(keyed_server + path).status_code == 401  # behind the key, like every route but the probes
    with GraspClient(keyed_server, api_key=api_key) as client:
        expected = client.grasp(scene.path, scene.prompt, steps=STEPS, num_grasps=NUM_GRASPS, seed=SEED)
    # The page itself is opened with the key (as an authenticating proxy would add it), then
    # the browser stops adding it: the page's own calls carry only what its key field holds.
    browser.execute_cdp_cmd("Network.enable", {})
    browser.execute_cdp_cmd("Network.setExtraHTTPHeaders", {"headers": {"Authorization": f"Bearer {api_key}"}})
    try:
        open_page(browser, keyed_server)
    finally:
        browser.execute_cdp_cmd("Network.setExtraHTTPHeaders", {"headers": {}})
    drop_file(browser, scene.path)
    wait(browser, "return !document.getElementById('submit').disabled")
    fill(browser, scene.prompt)
    submit_and_wait(browser)
    assert browser.execute_script("return window.llgdDemo.error.code") == "unauthorized"
    assert browser.execute_script("return window.llgdDemo.drawn") == 0
    assert "API key" in browser.find_element("id", "status").text
    fill(browser, scene.prompt, key=api_key)
    submit_and_wait(browser)
    assert_drawn(browser, expected)
