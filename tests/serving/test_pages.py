"""The browser view over HTTP (serving/routes/pages.py, sql.py, docs.py): what each page and
download holds, the video cache, and the SQL sandbox's refusals. A real uvicorn server of a
tiny store (tests/helpers/pages_store.py); the browser itself is tests/serving/
test_pages_browser.py."""

from __future__ import annotations

import base64
import io
import json
import os
import re
import shutil
import time
from html import unescape
from pathlib import Path

import httpx
import numpy as np
import pyarrow.parquet as pq
import pytest
from pages_store import FUTURE, HISTORY, N_FRAMES, OFFSETS, pages_app
from pydantic import ValidationError
from serving_server import serving
from video_frames import decode

from feature_store import catalog
from serving import video_cache
from serving.app import create_app
from serving.html import plotly_js
from serving.settings import Settings

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def http(pages_server):
    with httpx.Client(base_url=pages_server, timeout=120) as c:
        yield c


def page_data(html: str) -> dict:
    m = re.search(r'<script id="segment-data" type="application/json">(.*?)</script>', html, re.S)
    return json.loads(m.group(1))


def store_files(store: str) -> dict[str, tuple[int, int]]:
    out = {}
    for root, _, files in os.walk(store):
        for f in files:
            st = os.stat(os.path.join(root, f))
            out[os.path.join(root, f)] = (st.st_size, st.st_mtime_ns)
    return out


def test_index_lists_segments_with_the_newest_versions_mae(http, pages_world):
    r = http.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    html = r.text
    for split, seg in pages_world.segments.items():
        assert f'href="/segments/{seg}"' in html and f"<td>{split}</td>" in html
    # The newest version of each model is a column, older versions are not.
    assert "<th" in html and ">lstm_12:v0002</th>" in html and ">idm:v0001</th>" in html
    assert "lstm_12:v0001" not in html
    row = html.split(f'href="/segments/{pages_world.test_segment}"')[1].split("</tr>")[0]
    assert "0.100 / 0.100" in row and "0.500 / 0.500" in row
    # Dead letters: one names the training segment, one names none.
    train = html.split(f'href="/segments/{pages_world.segments["training"]}"')[1].split("</tr>")[0]
    assert 'class="num warn" data-value="1"' in train
    assert "1 dead letter name no" in " ".join(html.split())


def test_index_without_predictions_says_so(pages_world, tmp_path):
    """A store nothing was evaluated on (its copy without the predictions table's files)."""
    store = str(tmp_path / "store")
    shutil.copytree(pages_world.store, store, ignore=shutil.ignore_patterns("predictions"))
    settings = Settings(store=store, models_dir=pages_world.models,
                        cache_dir=str(tmp_path / "cache"))  # fmt: skip
    with serving(create_app(settings)) as url:
        html = httpx.get(url + "/", timeout=60).text
    assert "No model predictions in the store yet" in html
    assert "lstm_12" not in html and f'href="/segments/{pages_world.test_segment}"' in html


def test_segment_page_holds_the_videos_series_and_a_model_picker(http, pages_world):
    seg = pages_world.test_segment
    html = http.get(f"/segments/{seg}").text
    data = page_data(html)
    assert data["frame_index"] == list(range(N_FRAMES)) and data["fps"] == 10.0
    picker = html.split('id="model"')[1].split("</select>")[0]
    options = re.findall(r'<option value="([^"]*)"( selected)?>', picker)
    # Each model's versions, newest first; the first model's newest is shown.
    assert options == [("idm:v0001", " selected"), ("lstm_12:v0002", ""), ("lstm_12:v0001", "")]
    assert data["model"] == "idm:v0001"
    with catalog.connect(pages_world.store) as con:
        true_x = con.execute(
            "SELECT accel_long_mps2 FROM frames WHERE segment = ? ORDER BY frame_index", [seg]
        ).fetchnumpy()["accel_long_mps2"]
        objects = dict(con.execute(
            "SELECT frame_index, count(*) FROM objects WHERE segment = ? GROUP BY 1", [seg]
        ).fetchall())  # fmt: skip
    np.testing.assert_allclose(data["true"]["x"], true_x)
    # Horizon 1 of the windows ending at frames 9..14 predicts frames 10..15, off by -offset.
    picked = http.get(f"/segments/{seg}", params={"model": "lstm_12:v0001"}).text
    pred = page_data(picked)["predicted"]["x"]
    have = [i for i, v in enumerate(pred) if v is not None]
    assert have == list(range(HISTORY, N_FRAMES - FUTURE + 1))
    np.testing.assert_allclose([pred[i] for i in have], true_x[have] - OFFSETS["lstm_12"]["v0001"])
    assert "lstm_12:v0001&amp;" not in picked and 'value="lstm_12:v0001" selected' in picked
    assert {int(k): len(v) for k, v in data["objects"].items()} == objects
    for table in ("frames", "objects", "predictions"):
        assert f"/segments/{seg}/rows/{table}.csv" in html


@pytest.mark.parametrize(
    "query, message",
    [({"model": "nope:1"}, "model: no predictions of &#39;nope:1&#39;"),
     ({"camera": "SIDE_LEFT"}, "camera: segment has no &#39;SIDE_LEFT&#39; images")],
)  # fmt: skip
def test_a_model_or_camera_the_segment_lacks_is_422_naming_it(http, pages_world, query, message):
    r = http.get(f"/segments/{pages_world.test_segment}", params=query)
    assert r.status_code == 422 and message in r.text


def test_unknown_segment_is_404_and_user_input_is_escaped(http):
    r = http.get("/segments/<img src=x onerror=alert(1)>")
    assert r.status_code == 404
    assert "<img" not in r.text and "&lt;img src=x onerror=alert(1)&gt;" in r.text
    assert http.get("/segments/nope/video.mp4").status_code == 404
    assert http.get("/segments/nope/rows/frames.csv").status_code == 404
    r = http.get("/sql", params={"q": "SELECT '<b>bold</b>' AS x"})
    assert "<b>bold</b>" not in r.text and "&lt;b&gt;bold&lt;/b&gt;" in r.text


def test_segment_rows_download_as_csv_and_parquet(http, pages_world):
    seg = pages_world.test_segment
    csv = http.get(f"/segments/{seg}/rows/frames.csv")
    assert csv.status_code == 200 and csv.headers["content-type"].startswith("text/csv")
    assert len(csv.text.strip().splitlines()) == N_FRAMES + 1
    parquet = http.get(f"/segments/{seg}/rows/frames.parquet")
    got = pq.read_table(io.BytesIO(parquet.content))
    with catalog.connect(pages_world.store) as con:
        want = con.sql("SELECT * FROM frames WHERE segment = ? ORDER BY frame_index",
                       params=[seg]).to_arrow_table()  # fmt: skip
    assert got.equals(want)
    preds = http.get(f"/segments/{seg}/rows/predictions.csv").text.strip().splitlines()
    windows = N_FRAMES - FUTURE - HISTORY + 1
    assert len(preds) == 1 + 3 * windows * FUTURE * 2  # three versions, 5 horizons, 2 targets
    r = http.get(f"/segments/{seg}/rows/nope.csv")
    assert r.status_code == 404 and "table: no view" in r.text


def test_video_is_made_once_cached_outside_the_store_and_served_in_ranges(http, pages_world):
    seg = pages_world.test_segment
    before = store_files(pages_world.store)
    url = f"/segments/{seg}/video.mp4"
    params = {"model": "lstm_12:v0002", "camera": "FRONT"}
    r = http.get(url, params=params)
    assert r.status_code == 200 and r.headers["content-type"] == "video/mp4"
    videos = sorted(Path(pages_world.cache, "videos").glob("*.mp4"))
    assert len(videos) >= 1
    (path,) = [p for p in videos if p.read_bytes() == r.content]
    frames = decode(path)
    assert len(frames) == N_FRAMES and frames[0].shape == (720, 1280, 3)
    mtime = path.stat().st_mtime_ns
    again = http.get(url, params=params)
    assert again.content == r.content and path.stat().st_mtime_ns == mtime  # from the cache
    part = http.get(url, params=params, headers={"range": "bytes=0-99"})
    assert part.status_code == 206 and part.content == r.content[:100]
    assert store_files(pages_world.store) == before  # nothing written into the store


def test_video_key_changes_with_its_inputs_only(pages_world, monkeypatch, tmp_path):
    seg, store = pages_world.test_segment, pages_world.store
    key = video_cache.video_key(store, seg, "FRONT", "lstm_12:v0002")
    assert video_cache.video_key(store, seg, "FRONT", "lstm_12:v0002") == key
    assert video_cache.video_key(store, seg, "FRONT", "lstm_12:v0001") != key
    assert video_cache.video_key(store, seg, "SIDE_LEFT", "lstm_12:v0002") != key
    # Only the drawn version's predictions file is part of its key.
    v1 = Path(store, "predictions", "dataset_id=ds0", "model=lstm_12", "v0001.parquet")
    st = v1.stat()
    os.utime(v1, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    try:
        assert video_cache.video_key(store, seg, "FRONT", "lstm_12:v0002") == key
        assert video_cache.prediction_files(store, "lstm_12:v0001") == [str(v1)]
        # A rewritten file of the segment changes it.
        (frames,) = video_cache.fstore.segment_files(store, video_cache.schema.FRAMES, seg)
        fst = os.stat(frames)
        os.utime(frames, ns=(fst.st_atime_ns, fst.st_mtime_ns + 10**9))
        assert video_cache.video_key(store, seg, "FRONT", "lstm_12:v0002") != key
        os.utime(frames, ns=(fst.st_atime_ns, fst.st_mtime_ns))
        assert video_cache.video_key(store, seg, "FRONT", "lstm_12:v0002") == key
    finally:
        os.utime(v1, ns=(st.st_atime_ns, st.st_mtime_ns))
    monkeypatch.setattr(video_cache, "code_version", lambda: "other code")
    assert video_cache.video_key(store, seg, "FRONT", "lstm_12:v0002") != key


def test_cache_dir_inside_the_store_is_refused(pages_world):
    with pytest.raises(ValidationError, match="inside the store"):
        Settings(store=pages_world.store, cache_dir=os.path.join(pages_world.store, "c"))


def test_sql_answers_json_csv_and_html(http):
    q = "SELECT split, count(*) AS frames FROM frames GROUP BY 1 ORDER BY 1"
    r = http.get("/sql", params={"q": q, "format": "json"})
    assert r.status_code == 200
    body = r.json()
    assert body["rows"] == [{"split": "training", "frames": N_FRAMES},
                            {"split": "validation", "frames": N_FRAMES}]  # fmt: skip
    assert body["columns"][0]["name"] == "split" and body["truncated"] is False
    csv = http.get("/sql", params={"q": q, "format": "csv"})
    assert csv.text == f"split,frames\ntraining,{N_FRAMES}\nvalidation,{N_FRAMES}\n"
    assert csv.headers["x-drivecast-truncated"] == "false"
    html = http.get("/sql", params={"q": q}).text
    assert '<table id="result"' in html and f"<td>{N_FRAMES}</td>" in html
    assert "<b>frames</b>" in http.get("/sql").text  # the columns view as help
    q = "SELECT preview_jpeg FROM images LIMIT 1"
    jpeg = http.get("/sql", params={"q": q, "format": "json"}).json()["rows"][0]["preview_jpeg"]
    assert base64.b64decode(jpeg)[:2] == b"\xff\xd8"  # binary as base64, as drivecast sql


def test_sql_caps_rows(pages_world):
    with serving(pages_app(pages_world, sql_max_rows=50)) as url:
        body = httpx.get(url + "/sql", params={"q": "SELECT * FROM range(120)", "format": "json"},
                         timeout=60).json()  # fmt: skip
        html = httpx.get(url + "/sql", params={"q": "SELECT * FROM range(120)"}, timeout=60).text
    assert len(body["rows"]) == 50 and body["truncated"] is True and body["max_rows"] == 50
    table = html.split('<table id="result"')[1].split("</table>")[0]
    assert "there are more" in html and table.count("<tr><td>") == 50


@pytest.mark.parametrize(
    "sql, message",
    [
        ("COPY (SELECT 42) TO '{tmp}/out.csv'", "not COPY"),
        ("COPY (SELECT 42) TO '{store}/frames/x.parquet'", "not COPY"),
        ("ATTACH '{tmp}/x.db'", "not ATTACH"),
        ("SELECT * FROM read_csv('/etc/passwd')", "only the store's files can be read here"),
        ("SELECT * FROM read_text('/etc/passwd')", "refused: read_text lists files"),
        ("SELECT * FROM read_csv('{tmp}/../x.csv')", "only the store's files can be read here"),
        ("INSTALL httpfs", "not INSTALL"),
        ("SET enable_external_access = true", "not SET"),
        ("SELECT 1; CREATE TABLE t AS SELECT 1", "not CREATE"),
        ("SELEC 1", "syntax error"),
    ],
)
def test_sql_refuses_writes_and_files_outside_the_store(http, pages_world, tmp_path, sql,
                                                        message):  # fmt: skip
    q = sql.format(tmp=tmp_path, store=pages_world.store)
    before = store_files(pages_world.store)
    for fmt in ("json", "html", "csv"):
        r = http.get("/sql", params={"q": q, "format": fmt})
        assert r.status_code == 400, r.text
        text = r.json()["detail"] if fmt == "json" else unescape(r.text)
        assert message in text, text
        if fmt == "json":
            assert "\n" not in text
    assert list(tmp_path.iterdir()) == []
    assert store_files(pages_world.store) == before


def test_sql_query_is_stopped_after_the_timeout(pages_world):
    with serving(pages_app(pages_world, sql_timeout_s=0.5)) as url:
        r = httpx.get(url + "/sql", params={"q": "SELECT count(*) FROM range(10000000000000)",
                                            "format": "json"}, timeout=60)  # fmt: skip
        ok = httpx.get(url + "/sql", params={"q": "SELECT 1 AS one", "format": "json"})
    assert r.status_code == 400, r.text
    assert r.json()["detail"] == "the query was stopped after 0.5 s, the time limit of a query here"
    assert ok.status_code == 200, ok.text
    assert ok.json()["rows"] == [{"one": 1}]


def test_sql_is_503_while_every_query_process_is_taken(pages_world):
    import threading

    slow = "SELECT count(*) FROM range(100000) a, range(100000) b"
    app = pages_app(pages_world, sql_timeout_s=3.0, sql_workers=1, sql_queue=0)
    with serving(app) as url:
        httpx.get(url + "/sql", params={"q": "SELECT 1", "format": "json"}, timeout=60)
        running = threading.Thread(target=httpx.get, args=(url + "/sql",),
                                   kwargs={"params": {"q": slow}, "timeout": 60})  # fmt: skip
        running.start()
        time.sleep(0.5)
        r = httpx.get(url + "/sql", params={"q": "SELECT 1", "format": "json"}, timeout=60)
        running.join()
        ok = httpx.get(url + "/sql", params={"q": "SELECT 1 AS one", "format": "json"})
    assert r.status_code == 503 and r.headers["retry-after"] == "2"
    assert "running 1 queries and 0 more wait" in r.json()["detail"]
    assert ok.json()["rows"] == [{"one": 1}]


def test_sql_without_a_query(http):
    assert http.get("/sql").status_code == 200
    r = http.get("/sql", params={"format": "json"})
    assert r.status_code == 422 and r.json()["detail"].startswith("q:")
    r = http.get("/sql", params={"q": "SELECT 1", "format": "xml"})
    assert r.status_code == 422 and "format" in json.dumps(r.json())


def test_static_assets_are_served_from_the_packages(http):
    r = http.get("/static/plotly.min.js")
    assert r.status_code == 200 and r.content == plotly_js().read_bytes()
    for path in ("/static/pages/segment.js", "/static/pages/sort.js", "/static/pages/pages.css"):
        assert http.get(path).status_code == 200, path


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_api_docs_load_nothing_from_outside(http, page):
    html = http.get(page).text
    urls = re.findall(r'(?:src|href)="([^"]+)"', html) + re.findall(r"url: '([^']+)'", html)
    assert urls and all(u.startswith("/") for u in urls), urls
    for u in urls:
        assert http.get(u).status_code == 200, u
    assert "cdn" not in html and "fonts.googleapis" not in html
    assert http.get("/openapi.json").json()["info"]["title"] == "drivecast serving"
    assert not [p for p in http.get("/openapi.json").json()["paths"] if p.startswith("/segments")]


def test_viewer_page_browser_view_commands_work(pages_server):
    import subprocess

    page = Path(__file__).parents[2] / "docs" / "viewer.md"
    section = page.read_text().split("## The browser view (`drivecast serve`)")[1]
    (block,) = re.findall(r"```bash\n(.*?)```", section.split("\n## ")[0], re.S)
    serve, *curls = block.split("\ncurl")
    assert serve.startswith(".venv/bin/drivecast serve")
    script = "\n".join("curl" + c for c in curls).replace("localhost:8000", pages_server[7:])
    r = subprocess.run(["bash", "-euo", "pipefail", "-c", script], capture_output=True,
                       text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    rows, *csv = r.stdout.strip().splitlines()
    assert json.loads(rows) == [{"split": "training", "frames": N_FRAMES},
                                {"split": "validation", "frames": N_FRAMES}]  # fmt: skip
    assert csv[0] == "segment,frame_index,speed_long_mps" and len(csv) == 4


def test_a_segment_named_with_a_slash_has_its_page_and_rows(womd_pages):
    """A WOMD follower's segment is ``<scenario id>/<track id>``: its links quote the "/"
    (%2F), which is decoded before routing, and its routes still find it. WOMD has no images:
    its page shows the plots and objects without a video (no camera picker), its video is a
    404, and its rows download."""
    from urllib.parse import quote

    url, world, follower = womd_pages
    assert follower and "/" in follower
    path = f"/segments/{quote(follower, safe='')}"
    with httpx.Client(base_url=url, timeout=60) as c:
        index = c.get("/")
        assert index.status_code == 200
        assert f'href="{path}"' in index.text
        page = c.get(path)
        assert page.status_code == 200, page.text[:300]
        assert 'id="no-video"' in page.text and "<video" not in page.text
        assert 'id="camera"' not in page.text
        data = page_data(page.text)
        with catalog.connect(world.store) as con:
            (n,) = con.execute("SELECT count(*) FROM frames WHERE segment = ?",
                               [follower]).fetchone()  # fmt: skip
        assert len(data["frame_index"]) == n and data["objects"]
        assert c.get(f"{path}/video.mp4").status_code == 404
        rows = c.get(f"{path}/rows/frames.csv")
        assert rows.status_code == 200, rows.text[:300]
        header, *lines = rows.text.splitlines()
        col = header.split(",").index("segment")
        assert len(lines) == n and {line.split(",")[col] for line in lines} == {follower}
        assert c.get(f"/segments/{quote(follower + '9', safe='')}").status_code == 404


def test_a_rewritten_shard_changes_its_segments_video_key(tmp_path):
    """A WOMD segment's files are its shard's, one per table: a rewritten one changes the
    video's key of every segment in it."""
    import pages_store

    from feature_store import schema
    from feature_store import store as fstore

    world, follower = pages_store.build_womd(tmp_path)
    key = video_cache.video_key(world.store, follower, "FRONT", None)
    (frames,) = fstore.table_files(world.store, schema.FRAMES)
    fst = os.stat(frames)
    os.utime(frames, ns=(fst.st_atime_ns, fst.st_mtime_ns + 10**9))
    assert video_cache.video_key(world.store, follower, "FRONT", None) != key
