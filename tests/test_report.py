"""The HTML report (fgfusion.report) in a real browser: Debian's headless Chromium, driven by
chromedriver through Selenium, loads the report from file:// with the network off; the test reads
the rendered page. Tables equal the JSON, every plot rendered, no console errors, a screenshot is
kept (its path printed); names carrying <script>, quotes and </script> show as text and run nothing.

Where Chromium or chromedriver is absent the browser tests skip with the reason, unless
FGFUSION_REQUIRE_BROWSER=1 (set by .ci/run after installing them), under which they fail."""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("jinja2")
pytest.importorskip("plotly")

from fgfusion import report  # noqa: E402
from fgfusion.cli import main  # noqa: E402
from fgfusion.types import ImuData, OrientationTrack, Sequence  # noqa: E402

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
REQUIRE = os.environ.get("FGFUSION_REQUIRE_BROWSER") == "1"
ARTEFACTS = Path(os.environ.get("FGFUSION_TEST_ARTEFACTS", tempfile.gettempdir())) / "fgfusion-report-screenshots"

EVIL_SEQ = 'trial <script>window.__pwned_seq=1</script> "quoted" </script><img src=x onerror="window.__pwned_img=1">'
EVIL_METHOD = 'madgwick:note=</script><script>window.__pwned_method=1</script>"'


def _browser():
    missing = [n for n, p in (("chromium", CHROMIUM), ("chromedriver", CHROMEDRIVER)) if not p]
    try:
        import selenium  # noqa: F401
    except ImportError:
        missing.append("selenium (pip)")
    if missing:
        why = f"headless browser test needs {', '.join(missing)} (apt-get install chromium chromium-driver)"
        if REQUIRE:
            pytest.fail(why + "; FGFUSION_REQUIRE_BROWSER=1")
        pytest.skip(why)
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--disable-dev-shm-usage", "--window-size=1400,2200",
                 # no network at all: the page must work from file:// offline
                 "--proxy-server=127.0.0.1:9", "--proxy-bypass-list=<-loopback>"):
        opts.add_argument(flag)
    opts.add_argument(f"--user-data-dir={tempfile.mkdtemp(prefix='fgfusion-chromium-')}")
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(options=opts, service=Service(executable_path=CHROMEDRIVER))


def _open(driver, page: Path) -> list[dict]:
    from selenium.webdriver.support.ui import WebDriverWait

    driver.get(page.resolve().as_uri())
    WebDriverWait(driver, 60).until(lambda d: d.execute_script("return window.fgfusionReportReady === true"))
    return driver.get_log("browser")


def _screenshot(driver, name: str) -> Path:
    ARTEFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTEFACTS / f"{name}.png"
    height = driver.execute_script("return document.body.scrollHeight")
    driver.set_window_size(1400, min(int(height) + 100, 12000))
    driver.save_screenshot(str(path))
    print(f"screenshot: {path}")
    return path


def _sequence(name: str, seed: int) -> tuple[Sequence, dict[str, OrientationTrack]]:
    """A tiny sequence with truth, a movement mask and two estimates with known errors."""
    rng = np.random.default_rng(seed)
    n = 400
    t = np.arange(n) * 0.05
    yaw = 0.3 * np.sin(t)
    q = np.column_stack([np.cos(yaw / 2), np.zeros(n), np.zeros(n), np.sin(yaw / 2)])
    truth = OrientationTrack(t, q, frame="ENU")
    mask = (t > 5) & (t < 15)
    seq = Sequence(ImuData(t, rng.normal(0, 0.01, (n, 3)), np.tile([0, 0, 9.81], (n, 1))), name, "ENU",
                   truth=truth, meta={"score_mask": mask, "groups": ["undisturbed"]})
    tracks = {}
    for k, err in enumerate((0.01, 0.03)):
        e = yaw + err * (k + 1) * np.cos(3 * t)
        qe = np.column_stack([np.cos(e / 2), np.zeros(n), np.zeros(n), np.sin(e / 2)])
        cov = np.tile(np.eye(3) * (err ** 2), (n, 1, 1))
        tracks[["est-a", "est-b"][k]] = OrientationTrack(t, qe, cov=cov, frame="ENU")
    return seq, tracks


def _bench_json(tmp_path: Path, seq_names=("trial-1", "trial-2"), methods=("est-a", "est-b")) -> Path:
    """A tiny bench JSON with error series, scored by the bench's own scoring."""
    from fgfusion.metrics import score

    rows, series = [], {}
    for i, name in enumerate(seq_names):
        seq, tracks = _sequence(name, i)
        tracks = dict(zip(methods, tracks.values()))
        for m, tr in tracks.items():
            sc = score(tr, seq.truth, seq.meta["score_mask"])
            rows.append({"sequence": name, "method": m, "params": {}, "groups": ["undisturbed"],
                         "dataset": "tiny:set", **sc.as_dict(), "error": None})
        series[name] = report.error_series(seq, tracks)
    path = tmp_path / "bench.json"
    path.write_text(json.dumps({"rows": report.bench._jsonable(rows),
                                "meta": {"datasets": ["tiny:set"], "fgfusion_version": "test"},
                                "series": series}))
    return path


def _tune_json(tmp_path: Path) -> Path:
    grid = {"k_p": [0.1, 0.2, 0.3], "k_i": [0.0, 0.01]}
    seqs = ["trial-1", "trial-2"]
    rows = []
    for s_i, s in enumerate(seqs):
        for kp in grid["k_p"]:
            for ki in grid["k_i"]:
                tot = 1.0 + (kp - 0.2) ** 2 * 10 + ki * 5 + s_i
                rows.append({"sequence": s, "params": {"k_p": kp, "k_i": ki}, "total_rmse_deg": tot,
                             "heading_rmse_deg": tot * 0.8, "inclination_rmse_deg": tot * 0.3, "error": None})
    data = {"method": "mahony", "fixed_params": {}, "grid_values": grid, "grid": rows,
            "tagp": {"params": {"k_p": 0.2, "k_i": 0.0}, "index": 2, "mean_total_rmse_deg": 1.5},
            "topt": {s: {"params": {"k_p": 0.2, "k_i": 0.0}, "index": 2, "total_rmse_deg": 1.0 + i,
                         "heading_rmse_deg": 0.8 * (1.0 + i), "inclination_rmse_deg": 0.3 * (1.0 + i)}
                     for i, s in enumerate(seqs)},
            "meta": {"fgfusion_version": "test"}}
    path = tmp_path / "tune.json"
    path.write_text(json.dumps(data))
    return path


# ----------------------------------------------------------------------------------------------
# without a browser

def test_json_for_html_cannot_end_a_script_element():
    text = report.json_for_html({"a": "</script><script>alert(1)</script>", "b": "x & y > z", "c": "\u2028"})
    assert "<" not in text and ">" not in text and "&" not in text and "\u2028" not in text
    assert json.loads(text) == {"a": "</script><script>alert(1)</script>", "b": "x & y > z", "c": "\u2028"}


def test_report_command_writes_one_self_contained_page(tmp_path, capsys):
    out = tmp_path / "rep"
    assert main(["report", str(_bench_json(tmp_path)), str(_tune_json(tmp_path)), "-o", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["index.html"]
    page = (out / "index.html").read_text()
    # nothing fetched at view time: no element that loads anything (the browser test also checks
    # that the page requested no resource)
    low = page.lower()
    assert "<script src" not in low and "<link" not in low and "<img" not in low and "<iframe" not in low
    assert low.count("<script") == 3  # plotly inlined, the figures' JSON, the report's own code
    assert "wrote" in capsys.readouterr().out


def test_error_series_match_the_bench_scoring(tmp_path):
    """The series' RMSE over the shaded phases is the row's (same samples, same definitions)."""
    from fgfusion.metrics import score

    seq, tracks = _sequence("s", 0)
    s = report.error_series(seq, tracks, max_points=10_000)
    t = np.asarray(s["t"])
    inside = np.zeros(len(t), bool)
    for a, b in s["phases"]:
        inside |= (t >= a) & (t <= b)
    assert inside.sum() == seq.meta["score_mask"].sum()
    for name, tr in tracks.items():
        sc = score(tr, seq.truth, seq.meta["score_mask"])
        tot = np.asarray(s["methods"][name]["total"], dtype=float)[inside]
        assert math.isclose(np.sqrt(np.mean(tot ** 2)), sc.total_rmse_deg, rel_tol=1e-3)


# ----------------------------------------------------------------------------------------------
# in the browser

def _cells(driver, css: str) -> list[list[str]]:
    return driver.execute_script(
        "return Array.from(document.querySelectorAll(arguments[0] + ' tbody tr')).map("
        "r => Array.from(r.cells).map(c => [c.textContent.trim(), c.getAttribute('data-value'), c.className]))",
        css)


def test_report_in_headless_chromium_tables_equal_json_plots_render_no_errors(tmp_path):
    bench_json, tune_json = _bench_json(tmp_path), _tune_json(tmp_path)
    page = report.write_report([bench_json, tune_json], tmp_path / "rep")
    data = json.loads(bench_json.read_text())
    driver = _browser()
    try:
        logs = _open(driver, page)
        # per-trial tables: every cell's value is the JSON's (full precision in data-value, 3 decimals shown)
        for key in ("total_rmse_deg", "heading_rmse_deg", "inclination_rmse_deg"):
            methods = driver.execute_script(
                f"return Array.from(document.querySelectorAll('table.trials[data-metric={key}] thead th'))"
                ".slice(1).map(th => th.textContent)")
            assert methods == ["est-a", "est-b"]
            cells = _cells(driver, f"table.trials[data-metric={key}]")
            assert [c[0][0] for c in cells] == ["trial-1", "trial-2"]
            for row in cells:
                vals = []
                for m, (text, value, _) in zip(methods, row[1:]):
                    want = next(r[key] for r in data["rows"] if r["sequence"] == row[0][0] and r["method"] == m)
                    assert float(value) == want and float(text) == pytest.approx(want, rel=1e-3, abs=5e-4)
                    vals.append(want)
                best = [c[2] == "best" for c in row[1:]]
                assert best == [v == min(vals) for v in vals]
        # the leaderboard: the mean over the trials, ranked
        board = _cells(driver, "table.leaderboard")
        for _rank, method, n, total, *_ in board[: 2]:
            want = np.mean([r["total_rmse_deg"] for r in data["rows"] if r["method"] == method[0]])
            assert float(total[1]) == pytest.approx(want, rel=1e-12) and n[0] == "2"
        assert [b[1][0] for b in board[:2]] == ["est-a", "est-b"]  # est-a has the smaller errors
        # sorting: a click on the est-b column sorts the rows by it
        driver.execute_script("document.querySelector('table.trials th[data-method=\"est-b\"]').click()")
        col = [float(c[2][1]) for c in _cells(driver, "table.trials[data-metric=total_rmse_deg]")]
        assert col == sorted(col)
        # every plot rendered: a plotly SVG with drawn traces in each plot container
        plots = driver.execute_script(
            "return Array.from(document.querySelectorAll('div.plot')).map(d => ["
            "d.id, d.querySelectorAll('svg.main-svg').length, "
            "d.querySelectorAll('.scatterlayer .trace, .barlayer .trace, .heatmaplayer .hm, image, canvas').length,"
            "d.getBoundingClientRect().height])")
        assert len(plots) == 2 + 1 + 1  # two trials' error plots, consistency, the tune heatmap
        for pid, svgs, drawn, height in plots:
            assert svgs > 0 and drawn > 0 and height > 100, (pid, svgs, drawn, height)
        # the phases are shaded on the error plots
        shapes = driver.execute_script(
            "return document.querySelectorAll('#plot-err-0 .shapelayer path').length")
        assert shapes >= 3
        errors = [e for e in logs if e["level"] in ("SEVERE", "ERROR")]
        assert not errors, errors
        # nothing was fetched: the page is the only resource
        assert driver.execute_script("return performance.getEntriesByType('resource').length") == 0
        _screenshot(driver, "report")
    finally:
        driver.quit()


def test_report_escapes_names_from_the_data_in_headless_chromium(tmp_path):
    bench_json = _bench_json(tmp_path, seq_names=(EVIL_SEQ, "plain"), methods=(EVIL_METHOD, "est-b"))
    data = json.loads(bench_json.read_text())
    data["meta"]["datasets"] = ['evil:"</script><script>window.__pwned_ds=1</script>']
    for r in data["rows"]:
        r["dataset"] = data["meta"]["datasets"][0]
    bench_json.write_text(json.dumps(data))
    page = report.write_report([bench_json], tmp_path / "rep")
    driver = _browser()
    try:
        logs = _open(driver, page)
        pwned = driver.execute_script(
            "return Object.keys(window).filter(k => k.startsWith('__pwned'))")
        assert pwned == []
        assert driver.execute_script("return document.querySelectorAll('img').length") == 0
        # the names show as text, character for character
        seqs = [c[0][0] for c in _cells(driver, "table.trials[data-metric=total_rmse_deg]")]
        assert seqs == [EVIL_SEQ, "plain"]
        methods = driver.execute_script(
            "return Array.from(document.querySelectorAll('table.trials[data-metric=total_rmse_deg] thead th'))"
            ".slice(1).map(th => th.textContent)")
        assert methods == [EVIL_METHOD, "est-b"]
        assert EVIL_SEQ in driver.execute_script("return document.body.innerText")
        # and in the plots' legends and titles (plotly draws them as SVG text)
        legend = driver.execute_script(
            "return Array.from(document.querySelectorAll('#plot-err-0 .legendtext')).map(e => e.textContent)")
        assert EVIL_METHOD in legend
        # the only scripts on the page are the report's own three
        assert driver.execute_script("return document.scripts.length") == 3
        errors = [e for e in logs if e["level"] in ("SEVERE", "ERROR")]
        assert not errors, errors
        _screenshot(driver, "report-escaping")
    finally:
        driver.quit()


def test_bench_report_writes_the_page_and_its_data_with_error_series(tmp_path, capsys):
    out = tmp_path / "rep"
    assert main(["bench", "--dataset", "sim:thesis:duration_s=20", "--methods", "madgwick,mahony",
                 "--report", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["index.html", "report-data.json"]
    data = json.loads((out / "report-data.json").read_text())
    (name, series), = data["series"].items()
    assert name == data["rows"][0]["sequence"] and set(series["methods"]) == {"madgwick", "mahony"}
    assert len(series["t"]) == len(series["methods"]["madgwick"]["total"]) > 100
    # the page regenerates from its data
    assert main(["report", str(out / "report-data.json"), "-o", str(tmp_path / "again")]) == 0
    assert "report:" in capsys.readouterr().out


def test_a_grid_shows_its_best_settings_only(tmp_path):
    """A store of a parameter grid has thousands of settings: tables and leaderboards keep the
    best MAX_METHODS by mean total RMSE (the page stays readable), and say how many they left out."""
    rng = np.random.default_rng(0)
    rows = [{"sequence": s, "method": "mahony", "params": {"k_p": k}, "dataset": "d", "groups": [],
             "total_rmse_deg": float(rng.uniform(1, 10)), "error": None} for k in range(45) for s in ("a", "b")]
    src = report.Source("grid.json", "bench", rows=rows)
    ctx = report.build_context([src])
    means = {}
    for r in rows:
        means.setdefault(report.bench.method_label(r), []).append(r["total_rmse_deg"])
    best = sorted(means, key=lambda m: np.mean(means[m]))[: report.MAX_METHODS]
    table = next(t for t in ctx["tables"] if t["key"] == "total_rmse_deg")
    assert sorted(table["methods"]) == sorted(best) and table["omitted"] == 45 - report.MAX_METHODS
    board = ctx["boards"][0]
    assert [e["method"] for e in board["entries"]] == best and board["omitted"] == 45 - report.MAX_METHODS


def _word_tune_json(tmp_path: Path, grid: dict, name: str = "tune-words.json") -> Path:
    """A tune JSON whose grid holds words and None (``init=auto/broad``, ``x=none/1``)."""
    import itertools

    names = list(grid)
    rows = []
    for s_i, s in enumerate(("trial-1", "trial-2")):
        for j, combo in enumerate(itertools.product(*(grid[n] for n in names))):
            tot = 1.0 + 0.1 * j + s_i
            rows.append({"sequence": s, "params": dict(zip(names, combo)), "total_rmse_deg": tot,
                         "heading_rmse_deg": tot * 0.8, "inclination_rmse_deg": tot * 0.3, "error": None})
    first = dict(zip(names, (grid[n][0] for n in names)))
    data = {"method": "fg-batch", "fixed_params": {}, "grid_values": grid, "grid": rows,
            "tagp": {"params": first, "index": 0, "mean_total_rmse_deg": 1.5},
            "topt": {s: {"params": first, "index": 0, "total_rmse_deg": 1.0 + i} for i, s in enumerate(("trial-1", "trial-2"))},
            "meta": {}}
    path = tmp_path / name
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize("grid", [{"init": ["auto", "broad"]},
                                  {"init": ["auto", "broad"], "mag_delay_s": [None, 0.013, "estimate"]},
                                  {"use_mag": [True, False], "k_p": [0.1, 0.2]},
                                  {"init": ["auto", "broad"], "k_p": [0.1, 0.2], "k_i": [None, 0.0]}],
                         ids=["one-word-axis", "words-none-and-numbers", "booleans", "three-parameters"])
def test_report_on_a_tune_json_with_word_valued_grids(tmp_path, grid, capsys):
    """Grids of words, None and booleans (``init=auto/broad``, ``none``) are categorical axes: the
    report draws them with every value's label and the mean at each point (failed with a
    ValueError / an internal error before)."""
    path = _word_tune_json(tmp_path, grid)
    assert main(["report", str(path), "-o", str(tmp_path / "rep")]) == 0
    (section,) = report.build_context([report.load_source(path)])["tunes"]
    (fig,) = section["figures"]
    names = list(grid)
    trace = fig["data"][0]
    labels = [report._axis_label(v) for v in grid[names[0]]]
    assert list(trace["x"]) == (labels if any(isinstance(v, (str, bool)) or v is None for v in grid[names[0]])
                                else [float(v) for v in grid[names[0]]])
    data = json.loads(path.read_text())
    want = {}
    for r in data["grid"]:
        want.setdefault(tuple(r["params"][n] for n in names), []).append(r["total_rmse_deg"])
    if len(names) == 3:  # a slice through the TAGP (every first value here) along each parameter
        first = tuple(grid[n][0] for n in names)
        for c, n in enumerate(names):
            line = fig["data"][2 * c]
            pts = [first[:c] + (v,) + first[c + 1:] for v in grid[n]]
            assert list(line["y"]) == pytest.approx([np.mean(want[p]) for p in pts])
    elif len(names) == 2:
        z = trace["z"]
        for i, v0 in enumerate(grid[names[0]]):
            for j, v1 in enumerate(grid[names[1]]):
                assert z[j][i] == pytest.approx(np.mean(want[(v0, v1)]))
    else:
        assert list(trace["y"]) == pytest.approx([np.mean(want[(v,)]) for v in grid[names[0]]])
