"""The browser view in a real browser: headless Chromium (tests/helpers/browser.py) against a
real uvicorn server of the tiny store (tests/helpers/pages_store.py). Each page loads without
a console error; the segment page's video plays and the plots' cursor and objects follow it;
the SQL page shows a result and refuses a write. Skipped, saying why, where Chromium or its
driver is not installed (.ci/run installs both)."""

from __future__ import annotations

import browser
import cv2
import numpy as np
import pytest
from pages_store import FUTURE, HISTORY, N_FRAMES

from feature_store import catalog

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(browser.missing() is not None, reason=str(browser.missing())),
]
WAIT_S = 120


@pytest.fixture(scope="module")
def driver():
    with browser.chromium() as d:
        yield d


def wait_for(driver, script: str, timeout_s: float = WAIT_S):
    """The first truthy value of ``script`` (JavaScript returning a value), polled."""
    from selenium.webdriver.support.ui import WebDriverWait

    return WebDriverWait(driver, timeout_s, poll_frequency=0.1).until(
        lambda d: d.execute_script(script)
    )


def open_page(driver, url: str) -> None:
    browser.console(driver)  # forget the previous page's entries
    driver.get(url)
    wait_for(driver, "return document.readyState === 'complete'")


def not_blank(png: bytes) -> bool:
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    colours = len(np.unique(img.reshape(-1, 3), axis=0))
    return img.std() > 10 and colours > 200


def first_cells(driver) -> list[str]:
    return driver.execute_script(
        "return Array.from(document.querySelectorAll('#segments tbody tr'))"
        ".map(r => r.cells[0].textContent.trim())"
    )


def test_index_loads_sorts_and_shows_each_models_mae(driver, pages_server, pages_world):
    from selenium.webdriver.common.by import By

    open_page(driver, pages_server + "/")
    train, test = pages_world.segments["training"], pages_world.test_segment
    assert sorted(first_cells(driver)) == sorted([train, test])
    heads = {h.text.strip(): h for h in driver.find_elements(By.CSS_SELECTOR, "#segments th")}
    heads["dead letters"].click()  # ascending: the validation segment (0) first
    assert first_cells(driver) == [test, train]
    heads["dead letters"].click()
    assert first_cells(driver) == [train, test]
    heads["lstm_12:v0002"].click()  # the segment without predictions last, either way
    assert first_cells(driver) == [test, train]
    row = driver.find_element(By.XPATH, f"//tr[td/a[text()='{test}']]")
    assert "0.100 / 0.100" in row.text and "0.500 / 0.500" in row.text
    assert browser.errors(browser.console(driver)) == []


def test_segment_page_plays_the_video_with_plots_and_objects_in_step(driver, pages_server,
                                                                     pages_world):  # fmt: skip
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    seg = pages_world.test_segment
    open_page(driver, f"{pages_server}/segments/{seg}")
    # The video (made on this first request, then cached) plays: its time advances.
    wait_for(driver, "return document.getElementById('video').readyState >= 3")
    video = "document.getElementById('video')"
    start = wait_for(driver, f"const v = {video}; return !v.paused && v.currentTime > 0 && "
                             "[v.currentTime]")[0]  # fmt: skip
    # It advances (or loops past the end) by more than a few frames.
    wait_for(driver, f"return Math.abs({video}.currentTime - {start}) > 0.5", timeout_s=30)
    info = driver.execute_script(
        f"const v = {video}; return [v.paused, v.videoWidth, v.videoHeight, v.duration, v.error]"
    )
    paused, width, height, duration, error = info
    assert error is None and not paused and (width, height) == (1280, 720)
    assert duration == pytest.approx(N_FRAMES / 10, abs=0.15)
    # The plots: one point per frame; horizon 1 of the windows predicts frames 10..15.
    traces = driver.execute_script(
        "return document.getElementById('plot').data.map(t => [t.name, t.x.length, "
        "t.y.filter(v => v !== null).length])"
    )
    assert [t for t in traces if t[0] == "true x acc"] == [["true x acc", N_FRAMES, N_FRAMES]]
    windows = N_FRAMES - FUTURE - HISTORY + 1
    assert ["predicted x acc", N_FRAMES, windows] in traces
    assert all(n == N_FRAMES for _, n, _ in traces)
    # Seek to frame 7: the cursor, the label and the objects table follow.
    driver.execute_script(f"const v = {video}; v.pause(); v.currentTime = 0.75;")
    wait_for(driver, "return document.getElementById('objects-frame').textContent === '7'")
    cursor = driver.execute_script("return document.getElementById('plot').layout.shapes[0].x0")
    assert cursor == 7
    with catalog.connect(pages_world.store) as con:
        (n_objects,) = con.execute(
            "SELECT count(*) FROM objects WHERE segment = ? AND frame_index = 7", [seg]
        ).fetchone()
    rows = driver.find_elements(By.CSS_SELECTOR, "#objects tbody tr")
    assert len(rows) == n_objects > 0
    # What the browser shows is not blank: the page, and the video's own frame.
    assert not_blank(driver.get_screenshot_as_png())
    assert not_blank(driver.find_element(By.ID, "video").screenshot_as_png)
    assert browser.errors(browser.console(driver)) == []
    # The model picker reloads the page with that version's predictions.
    Select(driver.find_element(By.ID, "model")).select_by_value("lstm_12:v0001")
    wait_for(driver, "return location.search.includes('model=lstm_12%3Av0001') && "
                     "document.readyState === 'complete'")  # fmt: skip
    shown = driver.execute_script(
        "return JSON.parse(document.getElementById('segment-data').textContent).model"
    )
    assert shown == "lstm_12:v0001"
    wait_for(driver, "return document.getElementById('video').readyState >= 2")
    assert browser.errors(browser.console(driver)) == []


def test_a_page_without_images_follows_a_click_on_its_plots(driver, womd_pages):
    """A WOMD follower's page (no camera images, a "/" in its name): no video, the plots
    drawn, and a click on a plot moves the cursor and the objects, without a console error."""
    from urllib.parse import quote

    url, world, follower = womd_pages
    open_page(driver, f"{url}/segments/{quote(follower, safe='')}")
    assert driver.execute_script("return document.getElementById('video')") is None
    n = wait_for(driver, "const p = document.getElementById('plot'); "
                         "return p.data && p.data[0].x.length")  # fmt: skip
    with catalog.connect(world.store) as con:
        (frames,) = con.execute("SELECT count(*) FROM frames WHERE segment = ?",
                                [follower]).fetchone()  # fmt: skip
    assert n == frames
    # plotly's click event, as a click on frame 12's point raises it
    driver.execute_script("const p = document.getElementById('plot'); "
                          "p.emit('plotly_click', {points: [{x: p.data[0].x[12]}]});")  # fmt: skip
    wait_for(driver, "return document.getElementById('objects-frame').textContent === '12'")
    assert driver.execute_script("return document.getElementById('plot').layout.shapes[0].x0") == 12
    assert browser.errors(browser.console(driver)) == []


def test_sql_page_shows_a_result_and_refuses_a_write(driver, pages_server, tmp_path):
    from selenium.webdriver.common.by import By

    def run(query: str) -> None:
        box = driver.find_element(By.ID, "q")
        box.clear()
        box.send_keys(query)
        browser.console(driver)
        driver.execute_script("window.beforeRun = true")  # gone once the answer has loaded
        driver.find_element(By.ID, "run").click()
        wait_for(driver, "return !window.beforeRun && document.readyState === 'complete'")

    open_page(driver, pages_server + "/sql")
    run("SELECT split, count(*) AS frames FROM frames GROUP BY 1 ORDER BY 1")
    cells = driver.execute_script(
        "return Array.from(document.querySelectorAll('#result tbody tr'))"
        ".map(r => Array.from(r.cells).map(c => c.textContent))"
    )
    assert cells == [["training", str(N_FRAMES)], ["validation", str(N_FRAMES)]]
    assert browser.errors(browser.console(driver)) == []
    target = tmp_path / "out.csv"
    run(f"COPY (SELECT 42) TO '{target}'")
    message = driver.find_element(By.ID, "error").text
    assert "refused" in message and "not COPY" in message
    assert not target.exists()
    # The only console error is the browser's note of the page's own status, 400.
    assert all("status of 400" in e for e in browser.errors(browser.console(driver)))


def test_api_docs_render_offline(driver, pages_server):
    open_page(driver, pages_server + "/docs")
    title = wait_for(driver, "const t = document.querySelector('.swagger-ui .info .title'); "
                             "return t && t.textContent")  # fmt: skip
    assert title.startswith("drivecast serving")
    assert browser.errors(browser.console(driver)) == []
