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


def _open_folds_and_list_plots(driver) -> list:
    """Open every <details> (their plots are drawn when opened), wait until every plot is drawn;
    (id, plotly SVGs, drawn traces, height) per plot container."""
    from selenium.webdriver.support.ui import WebDriverWait

    driver.execute_script("document.querySelectorAll('details').forEach(d => { d.open = true; })")
    WebDriverWait(driver, 60).until(lambda d: d.execute_script(
        "return Array.from(document.querySelectorAll('div.plot')).every(p => p.querySelector('svg.main-svg'))"))
    return driver.execute_script(
        "return Array.from(document.querySelectorAll('div.plot')).map(d => ["
        "d.id, d.querySelectorAll('svg.main-svg').length, "
        "d.querySelectorAll('.scatterlayer .trace, .barlayer .trace, .heatmaplayer .hm, image, canvas').length,"
        "d.getBoundingClientRect().height])")


def _screenshot(driver, name: str) -> Path:
    ARTEFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTEFACTS / f"{name}.png"
    import time

    width = driver.get_window_size()["width"]  # the width the plots were drawn at
    height = driver.execute_script("return document.body.scrollHeight")
    driver.set_window_size(width, min(int(height) + 100, 12000))
    time.sleep(0.5)  # plotly's responsive relayout after the resize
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
    path.write_text(json.dumps({"rows": report.jsonable(rows),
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
        for _rank, method, _causal, n, total, *_ in board[: 2]:
            want = np.mean([r["total_rmse_deg"] for r in data["rows"] if r["method"] == method[0]])
            assert float(total[1]) == pytest.approx(want, rel=1e-12) and n[0] == "2"
        assert [b[1][0] for b in board[:2]] == ["est-a", "est-b"]  # est-a has the smaller errors
        # sorting: a click on the est-b column sorts the rows by it
        driver.execute_script("document.querySelector('table.trials th[data-method=\"est-b\"]').click()")
        col = [float(c[2][1]) for c in _cells(driver, "table.trials[data-metric=total_rmse_deg]")]
        assert col == sorted(col)
        # every plot rendered (those in closed folds once opened): a plotly SVG with drawn traces
        plots = _open_folds_and_list_plots(driver)
        # the dataset's bar chart and heatmap, two trials' error plots, consistency, the tune heatmap
        assert len(plots) == 2 + 2 + 1 + 1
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
    (section,) = ctx["datasets"]
    table = next(t for t in section["tables"] if t["key"] == "total_rmse_deg")
    assert sorted(table["methods"]) == sorted(best) and table["omitted"] == 45 - report.MAX_METHODS
    board = section["board"]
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
    categorical = len(names) == 2 or any(isinstance(v, (str, bool)) or v is None for v in grid[names[0]])
    assert list(trace["x"]) == (labels if categorical else [float(v) for v in grid[names[0]]])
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


# ----------------------------------------------------------------------------------------------
# a BROAD-sized report: 22 trials x 8 methods, one figure of methods x groups

BROAD_TRIALS = ("01_undisturbed_slow_rotation_A", "02_undisturbed_slow_rotation_B",
                "04_undisturbed_slow_rotation_with_breaks_A", "05_undisturbed_slow_rotation_with_breaks_B",
                "06_undisturbed_fast_rotation_A", "07_undisturbed_fast_rotation_B",
                "09_undisturbed_fast_rotation_with_breaks_B", "10_undisturbed_slow_translation_A",
                "11_undisturbed_slow_translation_B", "14_undisturbed_slow_translation_with_breaks_B",
                "15_undisturbed_fast_translation_A", "18_undisturbed_fast_translation_with_breaks_B",
                "21_undisturbed_fast_combined", "24_disturbed_tapping_A", "26_disturbed_phone_vibration_A",
                "28_disturbed_stationary_magnet_A", "30_disturbed_stationary_magnet_C",
                "31_disturbed_stationary_magnet_D", "32_disturbed_attached_magnet_1cm",
                "33_disturbed_attached_magnet_2cm", "35_disturbed_attached_magnet_4cm",
                "36_disturbed_attached_magnet_5cm")
BROAD_METHODS = ("vqf", "vqf-offline", "madgwick", "mahony", "ahrs-ekf", "fg-batch", "fg-isam2", "fg-fixed-lag")


def _broad_groups(name: str) -> list[str]:
    """The trial's groups as BROAD's trials.json gives them (from its name)."""
    g = ["all_trials"]
    if "_undisturbed_" in name:
        g += ["undisturbed", next(m for m in ("rotation", "translation", "combined") if m in name),
              "slow" if "_slow_" in name else "fast", "with_breaks" if "with_breaks" in name else "no_breaks"]
    else:
        g += ["disturbed", next(d for d in ("tapping", "vibration", "stationary_magnet", "attached_magnet") if d in name)]
    return g


def _broad_bench_json(tmp_path: Path) -> tuple[Path, list[dict]]:
    rng = np.random.default_rng(7)
    rows = []
    for t in BROAD_TRIALS:
        for k, m in enumerate(BROAD_METHODS):
            tot = float(rng.uniform(0.5, 3.0) + 0.2 * k)
            rows.append({"sequence": t, "method": m, "params": {}, "groups": _broad_groups(t), "dataset": "broad:b",
                         "total_rmse_deg": tot, "heading_rmse_deg": tot * 0.8, "inclination_rmse_deg": tot * 0.4,
                         "nees_mean": float(rng.uniform(1, 9)), "error": None})
    path = tmp_path / "broad-bench.json"
    path.write_text(json.dumps({"rows": rows, "meta": {"datasets": ["broad:b"]}}))
    return path, rows


def test_broad_report_is_one_figure_of_methods_by_groups(tmp_path):
    """No table twice: one leaderboard with BROAD's groups as columns (not a leaderboard per group),
    its cells the group means; the causal flag per method; the filter vs smoother pairs."""
    path, rows = _broad_bench_json(tmp_path)
    ctx = report.build_context([report.load_source(path)])
    (section,) = ctx["datasets"]
    board = section["board"]
    keys = [c["key"] for c in board["columns"]]
    # BROAD's paper figure: undisturbed by motion, disturbed by disturbance (speed and breaks cut across)
    assert keys == ["undisturbed", "rotation", "translation", "combined", "disturbed", "tapping", "vibration",
                    "stationary_magnet", "attached_magnet"]
    assert [(p["label"], p["span"]) for p in board["parents"]] == [("undisturbed", 4), ("disturbed", 5)]
    for e in board["entries"]:
        for c, cell in zip(board["columns"], e["cells"]):
            sel = [r["total_rmse_deg"] for r in rows if r["method"] == e["method"] and c["key"] in r["groups"]]
            assert cell["value"] == pytest.approx(np.mean(sel), rel=1e-12) and cell["n"] == cell["of"] == len(sel)
        assert e["total"] == pytest.approx(np.mean([r["total_rmse_deg"] for r in rows if r["method"] == e["method"]]))
    causal = {e["method"]: e["causal"]["text"] for e in board["entries"]}
    assert causal["vqf-offline"] == causal["fg-batch"] == "no" and causal["vqf"] == causal["fg-isam2"] == "yes"
    assert causal["fg-fixed-lag"] == "lag"
    pairs = {(p["filter"], p["smoother"]): p for p in section["pairs"]}
    assert set(pairs) == {("vqf", "vqf-offline"), ("fg-isam2", "fg-batch"), ("fg-fixed-lag", "fg-batch")}
    p = pairs[("fg-isam2", "fg-batch")]
    a = {r["sequence"]: r["total_rmse_deg"] for r in rows if r["method"] == "fg-isam2"}
    b = {r["sequence"]: r["total_rmse_deg"] for r in rows if r["method"] == "fg-batch"}
    assert p["filter_mean"] == pytest.approx(np.mean(list(a.values()))) and p["n"] == 22
    assert p["smoother_better"] == sum(b[s] < a[s] for s in a)
    # rows carrying the causal flag (fgfusion's online methods) win over the registry
    rows2 = [{**r, "causal": True, "lookahead_s": 1.5} if r["method"] == "fg-fixed-lag" else r for r in rows]
    src = report.Source("b.json", "bench", rows=rows2)
    (sec2,) = report.build_context([src])["datasets"]
    assert {e["method"]: e["causal"]["text"] for e in sec2["board"]["entries"]}["fg-fixed-lag"] == "1.5 s ahead"


def _canvas_stats(driver, element) -> tuple[float, int]:
    """(standard deviation of the grey levels, distinct colours) of an element's pixels."""
    import io

    from PIL import Image

    img = Image.open(io.BytesIO(element.screenshot_as_png)).convert("RGB")
    a = np.asarray(img, dtype=float)
    return float(a.mean(axis=2).std()), len(set(map(tuple, a.reshape(-1, 3)[::7].astype(int))))


def test_broad_report_in_headless_chromium_two_screens_numbers_charts(tmp_path):
    """22 trials x 8 methods in the browser: the leaderboard's numbers are the group means, the bar
    chart's bars and the heatmap's cells are the JSON's, every chart is drawn (pixels, not a blank
    box), no table appears twice, and the leaderboard, the bar chart, the heatmap and the pairs fit
    in two screens (1600 x 1000)."""
    path, rows = _broad_bench_json(tmp_path)
    page = report.write_report([path], tmp_path / "rep")
    driver = _browser()
    try:
        driver.set_window_size(1600, 1000)
        logs = _open(driver, page)
        assert driver.execute_script("return document.querySelectorAll('table.leaderboard').length") == 1
        heads = driver.execute_script(
            "return Array.from(document.querySelectorAll('table.leaderboard thead tr:last-child th')).map(t => t.textContent)")
        assert heads[:7] == ["rank", "method", "causal", "n", "total°", "heading°", "inclination°"]
        assert heads[7:11] == ["undisturbed (13)", "rotation (7)", "translation (5)", "combined (1)"]
        board = _cells(driver, "table.leaderboard")
        assert len(board) == 8
        groups = driver.execute_script(
            "return Array.from(document.querySelectorAll('table.leaderboard th.group')).map(t => t.dataset.group)")
        assert len(groups) == len(heads) - 7 == 9
        for line in board:
            method = line[1][0]
            for g, (text, value, _) in zip(groups, line[7:]):
                sel = [r["total_rmse_deg"] for r in rows if r["method"] == method and (g == "all" or g in r["groups"])]
                assert float(value) == pytest.approx(np.mean(sel), rel=1e-12), (method, g)
                assert float(text) == pytest.approx(np.mean(sel), abs=0.0051)  # shown to 2 decimals
        totals = [float(line[4][1]) for line in board]
        assert totals == sorted(totals)
        # the bar chart: a bar per method and group, the group means
        bars = driver.execute_script(
            "var gd = document.querySelector('div.plot.bars'); return gd.data.map(t => [t.name, t.x, t.y])")
        assert sorted(b[0] for b in bars) == sorted(BROAD_METHODS)
        for name, x, y in bars:
            assert len(x) == 1 + len(groups)  # "all", then the leaderboard's groups
            for g, v in zip(["all"] + groups, y):
                sel = [r["total_rmse_deg"] for r in rows if r["method"] == name and (g == "all" or g in r["groups"])]
                assert v == pytest.approx(np.mean(sel), rel=1e-12)
        assert driver.execute_script("return document.querySelectorAll('div.plot.bars .barlayer .point').length") \
            == 8 * len(bars[0][1])
        # the heatmap: trial x method, the JSON's values
        hm = driver.execute_script("var gd = document.querySelector('div.plot.heatmap'); "
                                   "return [gd.data[0].x, gd.data[0].y, gd.data[0].customdata, gd.data[0].z]")
        assert hm[1] == list(BROAD_TRIALS) and sorted(hm[0]) == sorted(BROAD_METHODS)
        for i, t in enumerate(hm[1]):
            for j, m in enumerate(hm[0]):
                want = next(r["total_rmse_deg"] for r in rows if r["sequence"] == t and r["method"] == m)
                assert hm[2][i][j] == want and hm[3][i][j] == pytest.approx(np.log10(want))  # coloured on a log scale
        # every chart drawn: pixels vary inside each plot box
        from selenium.webdriver.common.by import By

        for el in driver.find_elements(By.CSS_SELECTOR, "div.plot.bars, div.plot.heatmap, div.plot.pairs"):
            driver.execute_script("arguments[0].scrollIntoView()", el)
            spread, colours = _canvas_stats(driver, el)
            assert spread > 10 and colours > 20, (el.get_attribute("id"), spread, colours)
        # no table twice
        texts = driver.execute_script("return Array.from(document.querySelectorAll('table')).map(t => t.textContent)")
        assert len(texts) == len(set(texts)), "a table appears twice"
        # two screens: the figure of the results ends within 2 x 1000 px
        bottom = driver.execute_script(
            "return Math.max(...Array.from(document.querySelectorAll('table.leaderboard, div.plot.bars, "
            "div.plot.heatmap, .figrow.pairs')).map(e => e.getBoundingClientRect().bottom + window.scrollY))")
        assert bottom <= 2000, bottom
        errors = [e for e in logs if e["level"] in ("SEVERE", "ERROR")]
        assert not errors, errors
        driver.execute_script("window.scrollTo(0, 0)")
        _screenshot(driver, "report-broad")
    finally:
        driver.quit()


# ----------------------------------------------------------------------------------------------
# a store used across code versions (issue 34 item 1)

def _two_version_store(tmp_path: Path) -> Path:
    """A store holding madgwick on two sequences from an old code, then again from a new one (and
    mahony from the old code only), as a store kept across versions does."""
    from fgfusion.store import ResultStore

    st = ResultStore(tmp_path / "s.jsonl")
    for code, total in (("old-code-digest", 5.0), ("new-code-digest", 1.0)):
        with st.path.open("a") as f:
            f.write(json.dumps({"code": code, "identity": {"git": code[:3] + "1234567", "dependencies": {}}}) + "\n")
        items, runs = [], []
        for s in ("a", "b"):
            methods = [("madgwick", total)] + ([("mahony", 7.0)] if code.startswith("old") else [])
            for m, v in methods:
                items.append((f"{code}-{s}-{m}", {"sequence": s, "method": m, "params": {}, "groups": [],
                                                  "total_rmse_deg": v + (s == "b"), "error": None}))
                runs.append({"dataset": "d:x", "sequence": s, "method": m, "code": code})
        st.codes[code] = {}
        st.append(items, runs)
    return st.path


def test_a_store_of_two_code_versions_shows_each_method_newest_code_once(tmp_path):
    """The leaderboard and the per-trial table agree (before: the leaderboard averaged both
    versions, the table showed the last row); the page says the store holds two versions."""
    src = report.load_source(_two_version_store(tmp_path))
    ctx = report.build_context([src])
    (section,) = ctx["datasets"]
    board = {e["method"]: e for e in section["board"]["entries"]}
    assert set(board) == {"madgwick", "mahony"}  # mahony: its newest (the old) code's rows
    assert board["madgwick"]["total"] == pytest.approx(1.5) and board["mahony"]["total"] == pytest.approx(7.5)
    table = next(t for t in section["tables"] if t["key"] == "total_rmse_deg")
    col = table["methods"].index("madgwick")
    assert [r["cells"][col]["value"] for r in table["rows"]] == [1.0, 2.0]
    v = ctx["versions"]
    assert v["several"] and [c["name"] for c in v["codes"]] == ["old1234", "new1234"] and v["older_rows"] == 2
    page = report.render(ctx)
    assert "2 code versions" in page and "--all-versions" in page


def test_report_all_versions_compares_them_side_by_side(tmp_path, capsys):
    path = _two_version_store(tmp_path)
    ctx = report.build_context([report.load_source(path)], all_versions=True)
    board = {e["method"]: e["total"] for e in ctx["datasets"][0]["board"]["entries"]}
    assert board == {"madgwick @new1234": pytest.approx(1.5), "madgwick @old1234": pytest.approx(5.5),
                     "mahony @old1234": pytest.approx(7.5)}
    assert main(["report", str(path), "--all-versions", "-o", str(tmp_path / "rep")]) == 0
    assert "madgwick @old1234" in (tmp_path / "rep" / "index.html").read_text()


def test_method_label_keeps_the_calibration():
    """Runs with different calibration files are different methods (before: merged)."""
    a = {"method": "ahrs-ekf", "params": {"calibration": "cal-a.json"}}
    b = {"method": "ahrs-ekf", "params": {"calibration": "cal-b.json"}}
    assert report.bench.method_label(a) != report.bench.method_label(b)
    assert "cal-a.json" in report.bench.method_label(a)


def test_a_split_tune_json_shows_the_development_and_the_held_out_half(tmp_path):
    """With --split the grid's means are drawn per half: the development half (where TAGP was
    chosen) and the held-out one, each its own sequences' mean (before: one mean over both)."""
    path = _tune_json(tmp_path)
    data = json.loads(path.read_text())
    data["split"] = {"development": ["trial-1"], "held_out": ["trial-2"], "held_out_mean_total_rmse_deg": 2.0}
    path.write_text(json.dumps(data))
    (section,) = report.build_context([report.load_source(path)])["tunes"]
    (fig,) = section["figures"]
    heat = [t for t in fig["data"] if t["type"] == "heatmap"]
    assert len(heat) == 2
    for trace, seq in zip(heat, ("trial-1", "trial-2")):
        for i, kp in enumerate(data["grid_values"]["k_p"]):
            for j, ki in enumerate(data["grid_values"]["k_i"]):
                want = next(r["total_rmse_deg"] for r in data["grid"] if r["sequence"] == seq
                            and r["params"] == {"k_p": kp, "k_i": ki})
                assert trace["z"][j][i] == pytest.approx(want)
    assert [a["text"] for a in fig["layout"]["annotations"]][:2] == ["development (1 sequences)", "held out (1 sequences)"]


def test_a_grid_of_smoother_settings_pairs_its_best_setting_once(tmp_path):
    """A store of two tune grids (fg-isam2 x 9, fg-batch x 18 settings): one pair, of each method's
    best-ranked setting (before: a pair per combination of settings, and an IndexError past ten)."""
    rows = []
    for m, n in (("fg-isam2", 9), ("fg-batch", 18)):
        for k in range(n):
            for s in ("a", "b"):
                rows.append({"sequence": s, "method": m, "params": {"k": k}, "groups": [], "dataset": "d",
                             "total_rmse_deg": 1.0 + k + (m == "fg-isam2") + (s == "b"), "error": None})
    (section,) = report.build_context([report.Source("grid.json", "bench", rows=rows)])["datasets"]
    assert [(p["filter"], p["smoother"]) for p in section["pairs"]] == [("fg-isam2:k=0", "fg-batch:k=0")]
    assert section["pairs"][0]["smoother_better"] == 2
