"""The results page at /ui, end to end: a real `irc serve` (API + embedded worker) and headless
Chromium driven by Selenium. A lab enters its key, uploads trials, sees the list, watches a fit's
progress update live and reads the finished fit's estimates and report figures. A second test,
against a server without its worker (jobs finished by hand), compares a fit with the others of its
dataset and follows a recovery check of its design to its table and figure. Two more, against the
same kind of server, ask a fit "Which trials next?" (the design job run here) and follow a group fit
(its cells fitted here) from its progress to its population, condition effects and forest plot,
and start one from the page's form.

Screenshots of the key states (ui-list.png, ui-running.png, ui-report.png, ui-compare-recovery.png,
ui-design.png, ui-group-fit.png, ui-group-fit-form.png) are checked to be valid PNGs of the expected
size and not blank, and written to a temporary folder; with IRC_UPDATE_SCREENSHOTS=1 they replace the reference copies
kept in tests/screenshots/.

Needs Debian's chromium and chromium-driver and the selenium package: without them the browser
test skips, unless IRC_REQUIRE_SERVICES=1 (as in .ci/run), which makes it a failure.
"""

from __future__ import annotations

import csv
import io
import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import httpx
import pytest

from tests.app.shipped import DEFAULT, DEFAULT_ALIAS
from tests.conftest import REQUIRE_SERVICES
from tests.helpers.api import free_port, new_key
from tests.helpers.processes import IRC, stop_server

SHOTS = (
    Path(__file__).parents[2] / "screenshots"
    if os.environ.get("IRC_UPDATE_SCREENSHOTS") == "1"
    else Path(tempfile.mkdtemp(prefix="irc-ui-shots-"))
)
WINDOW = (1280, 1000)
# Long enough to watch it run (a few seconds of EM), short enough for the suite.
FIT_OPTIONS = {
    "particles": 8,
    "max_iterations": 8,
    "seed": 1,
    "report": True,
    "refine_iterations": 0,
    "optimizer": "adam",
    "starts": 1,
}


# ---------------------------------------------------------------- the routes, without a browser


@pytest.fixture
def ui_client(tmp_path):
    from fastapi.testclient import TestClient

    from app.core.settings import Settings
    from app.main import create_app

    app = create_app(
        Settings(home=tmp_path / "home", database_url=f"sqlite:///{tmp_path / 'irc.db'}"), run_reaper=False
    )
    return TestClient(app)


def test_ui_serves_only_its_files_with_a_strict_policy(ui_client):
    page = ui_client.get("/ui")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    csp = page.headers["content-security-policy"]
    for directive in ("default-src 'self'", "script-src 'self'", "img-src 'self' blob: data:", "object-src 'none'"):
        assert directive in csp
    assert "unsafe-inline" not in csp and "unsafe-eval" not in csp
    assert page.headers["x-content-type-options"] == "nosniff"
    # No inline script or style: everything the page runs comes from /ui/static/.
    assert not re.search(r"<script(?![^>]*\bsrc=)", page.text)
    assert "<style" not in page.text and " style=" not in page.text
    for name, media in (("app.js", "text/javascript"), ("style.css", "text/css")):
        r = ui_client.get(f"/ui/static/{name}")
        assert r.status_code == 200 and r.headers["content-type"].startswith(media), name
        assert r.headers["content-security-policy"] == csp
    for name in ("index.html", "ui.py", "..%2Fapi%2Froutes%2Fui.py", "%2e%2e", "app.js%00", ".env"):
        assert ui_client.get(f"/ui/static/{name}").status_code == 404, name
    assert ui_client.get("/ui/static/../deps.py").status_code == 404
    assert ui_client.get("/ui/", follow_redirects=False).headers["location"] == "/ui"
    # Pages, not API operations: the OpenAPI document (and so schemathesis) does not see them.
    assert not [p for p in ui_client.get("/openapi.json").json()["paths"] if p.startswith("/ui")]


# ---------------------------------------------------------------- the browser


def _chromium():
    """(chromium, chromedriver) or a skip (a failure under IRC_REQUIRE_SERVICES=1)."""
    missing = []
    try:
        import selenium  # noqa: F401
    except ImportError:
        missing.append("the selenium package (pip install -e '.[dev]')")
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if not browser:
        missing.append("chromium (apt-get install chromium)")
    if not driver:
        missing.append("chromedriver (apt-get install chromium-driver)")
    if missing:
        message = "browser test needs " + ", ".join(missing)
        if REQUIRE_SERVICES:
            pytest.fail(message + "; IRC_REQUIRE_SERVICES=1 makes this a failure")
        pytest.skip(message)
    return browser, driver


@pytest.fixture
def served(tmp_path):
    """A real `irc serve` (API + worker) on a free port, and a lab key for it."""
    yield from _serve(tmp_path)


@pytest.fixture
def served_api_only(tmp_path):
    """`irc serve --no-worker`: jobs stay queued until the test finishes them by hand."""
    yield from _serve(tmp_path, "--no-worker")


def served_settings(tmp_path):
    """The settings of the server `_serve` starts under tmp_path: its home, database and artifacts,
    for a test that finishes the server's jobs by hand."""
    from app.core.settings import Settings

    home = (tmp_path / "var").resolve()
    return Settings(home=home, database_url=f"sqlite:///{home / 'irc.db'}", artifact_dir=home / "artifacts")


def _serve(tmp_path, *args: str):
    """(base URL, lab key, log) of a real `irc serve` with its home under tmp_path/var."""
    port = free_port()
    env = {
        **os.environ,
        "IRC_HOME": str(tmp_path / "var"),
        "IRC_PORT": str(port),
        "IRC_TORCH_THREADS": "1",
        "OMP_NUM_THREADS": "1",
        "IRC_REAPER_INTERVAL_SECONDS": "0.5",
        "IRC_DESIGN_PARTICLES": "16",  # a design's particles: the cheapest the design tests use
    }
    env.pop("IRC_DATABASE_URL", None), env.pop("IRC_BROKER_URL", None)
    log = tmp_path / "serve.log"
    with open(log, "wb") as out:
        server = subprocess.Popen([IRC, "serve", *args], env=env, stdout=out, stderr=subprocess.STDOUT, cwd=tmp_path)
    try:
        deadline = time.monotonic() + 90
        while "Uvicorn running" not in log.read_text():
            assert server.poll() is None and time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(0.2)
        # The key written to the server's database from here (`irc keys create` has its own tests).
        yield f"http://127.0.0.1:{port}", new_key(served_settings(tmp_path), "ui-lab"), log
    finally:
        stop_server(server, log)


@pytest.fixture
def browser():
    chromium, chromedriver = _chromium()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--force-device-scale-factor=1",
        "--hide-scrollbars",
        "--lang=en-GB",
        f"--window-size={WINDOW[0]},{WINDOW[1]}",
    ):
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(chromedriver), options=options)
    try:
        yield driver
    finally:
        driver.quit()


def check_screenshot(png: bytes, name: str, size: tuple[int, int]) -> Path:
    """A valid PNG of `size` that shows something (not one flat colour), saved under SHOTS."""
    from PIL import Image, ImageStat

    assert png[:8] == b"\x89PNG\r\n\x1a\n", f"{name}: not a PNG"
    image = Image.open(io.BytesIO(png))
    image.load()
    assert image.format == "PNG" and image.size == size, (name, image.size, size)
    gray = image.convert("L")
    assert ImageStat.Stat(gray).stddev[0] > 12, f"{name}: looks blank"
    colours = image.convert("RGB").getcolors(maxcolors=1 << 20)
    assert colours is None or len(colours) > 64, f"{name}: only {len(colours)} colours"
    SHOTS.mkdir(exist_ok=True)
    path = SHOTS / name
    path.write_bytes(png)
    return path


def viewport_screenshot(driver, name: str) -> Path:
    size = tuple(driver.execute_script("return [innerWidth * devicePixelRatio, innerHeight * devicePixelRatio]"))
    return check_screenshot(driver.get_screenshot_as_png(), name, size)


def page_screenshot(driver, name: str, max_height: int = 4000) -> Path:
    """The whole page (up to max_height CSS pixels), through the DevTools protocol."""
    import base64

    width, height = driver.execute_script(
        "return [document.documentElement.clientWidth, document.documentElement.scrollHeight]"
    )
    height = min(height, max_height)
    shot = driver.execute_cdp_cmd(
        "Page.captureScreenshot",
        {
            "format": "png",
            "captureBeyondViewport": True,
            "clip": {"x": 0, "y": 0, "width": width, "height": height, "scale": 1},
        },
    )
    return check_screenshot(base64.b64decode(shot["data"]), name, (width, height))


def waiter(d, log: Path):
    """wait(predicate, timeout, what): the predicate's first truthy answer, polled every 0.1 s; on a
    timeout an AssertionError with the page's text and the server's log."""
    from selenium.common.exceptions import NoSuchElementException, StaleElementReferenceException
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    def wait(predicate, timeout=30, what="the page"):
        try:
            # The lists re-render while a fit runs: an element found a moment ago may be gone.
            return WebDriverWait(
                d,
                timeout,
                poll_frequency=0.1,
                ignored_exceptions=(NoSuchElementException, StaleElementReferenceException),
            ).until(lambda _: predicate())
        except Exception as e:
            raise AssertionError(
                f"timed out waiting for {what}: {type(e).__name__}\n"
                f"page: {d.find_element(By.TAG_NAME, 'main').text[:2000]}\n"
                f"log: {log.read_text()[-2000:]}"
            ) from None

    return wait


@pytest.mark.browser
def test_results_page_end_to_end(browser, served, tmp_path, simulated_csv):
    from selenium.common.exceptions import StaleElementReferenceException
    from selenium.webdriver.common.by import By

    base, key, log = served
    d = browser
    wait = waiter(d, log)

    def js(script, *args):
        return d.execute_script(script, *args)

    # Key entry: a wrong key is refused on the page; the right one is kept in sessionStorage only.
    d.get(base + "/ui")
    field = wait(lambda: d.find_element(By.ID, "api-key"), what="the key form")
    assert d.find_element(By.CSS_SELECTOR, "label[for=api-key]").text == "API key"
    field.send_keys("irc_0000000000000000_not-a-key")
    d.find_element(By.CSS_SELECTOR, "#key-form button[type=submit]").click()
    wait(lambda: "did not accept" in d.find_element(By.ID, "key-error").text, what="the refusal")
    assert js("return sessionStorage.getItem('irc.apiKey')") is None
    field.clear()
    field.send_keys(key)
    d.find_element(By.CSS_SELECTOR, "#key-form button[type=submit]").click()
    wait(lambda: "No datasets yet" in d.find_element(By.ID, "datasets").text, what="the empty list")
    assert js("return sessionStorage.getItem('irc.apiKey')") == key and key not in d.current_url
    assert js("return localStorage.length") == 0 and key not in js("return document.cookie")

    # Upload through the form.
    upload_file = tmp_path / "mouse7.csv"
    upload_file.write_bytes(simulated_csv)
    form = d.find_element(By.CSS_SELECTOR, "#upload-form")
    form.find_element(By.XPATH, "..").find_element(By.TAG_NAME, "summary").click()
    d.find_element(By.ID, "upload-file").send_keys(str(upload_file))
    d.find_element(By.ID, "upload-name").send_keys("mouse 7")
    d.find_element(By.CSS_SELECTOR, "#upload-form button[type=submit]").click()
    wait(lambda: d.find_elements(By.CSS_SELECTOR, "#datasets-table tbody tr"), what="the uploaded dataset")
    assert "mouse 7" in d.find_element(By.ID, "datasets-table").text

    with httpx.Client(base_url=base, headers={"X-API-Key": key}, timeout=30) as api:
        dataset = api.get("/v1/datasets").json()["items"][0]
        assert dataset["name"] == "mouse 7"
        r = api.post("/v1/fits", json={"dataset": dataset["id"], "options": FIT_OPTIONS})
        assert r.status_code == 202, r.text
        fit_id = r.json()["id"]

        # The list (a reload keeps the key: it is the same tab's session) shows the dataset and its fit.
        d.refresh()
        fit_link = f"a[href='#/fits/{fit_id}']"
        wait(lambda: d.find_element(By.CSS_SELECTOR, fit_link), what="the fit in the list")

        def listed():
            row = d.find_element(By.CSS_SELECTOR, f"tr[data-dataset='{dataset['id']}']")
            return (
                [c.text for c in row.find_elements(By.TAG_NAME, "td")][:2],
                row.find_element(By.CSS_SELECTOR, f"{fit_link} .badge").text,
            )

        cells, status = wait(listed, what="the dataset row")
        assert cells == [str(dataset["n_trials"]), str(dataset["n_steps"])], cells
        assert status in ("queued", "running")
        viewport_screenshot(d, "ui-list.png")

        # Open the fit while it is queued or running: progress updates in place, polled about once a second.
        wait(lambda: d.find_element(By.CSS_SELECTOR, fit_link).click() or True, what="the click on the fit")
        wait(lambda: d.find_element(By.ID, "fit").get_attribute("data-fit") == fit_id, what="the fit view")
        js(
            "window.__calls = []; const f = window.fetch;"
            "window.fetch = (u, o) => { window.__calls.push(String(u)); return f(u, o); };"
        )
        article = d.find_element(By.ID, "fit")

        def iteration() -> int:
            try:
                found = d.find_elements(By.ID, "fit-iteration")
                return int(found[0].text) if found and found[0].text.isdigit() else 0
            except StaleElementReferenceException:  # replaced by the next poll as we read it
                return iteration()

        wait(lambda: article.get_attribute("data-status") == "running" and iteration() >= 1, 120, "the fit to run")
        first = iteration()
        wait(lambda: iteration() > first, 60, "the iteration to advance")
        assert article.get_attribute("data-status") in ("running", "succeeded")
        if article.get_attribute("data-status") == "running":
            # Read through wait(): each poll replaces these elements, possibly as they are read.
            assert wait(lambda: d.find_element(By.CSS_SELECTOR, "#fit-state .badge").text) == "running"
            current = wait(
                lambda: (
                    len(d.find_elements(By.CSS_SELECTOR, "#theta-current tbody tr")),
                    d.find_element(By.ID, "theta-current").text,
                    d.find_element(By.ID, "fit-progress").text,
                ),
                what="the current θ",
            )
            assert current[0] == 9 and "m/s" in current[1] and "EM: step" in current[2], current
            step = int(wait(lambda: d.find_element(By.ID, "fit-step").text, what="the step"))
            assert 1 <= step <= FIT_OPTIONS["max_iterations"]  # EM's own step of its own cap
            viewport_screenshot(d, "ui-running.png")
        else:  # pragma: no cover - a machine fast enough to finish between two reads
            pytest.fail("the fit finished before its running state could be captured")

        # Finished: estimates with intervals and units, the report's figures from blob: URLs.
        wait(lambda: article.get_attribute("data-status") == "succeeded", 150, "the fit to succeed")
        # The result comes first; the report after it ("being built…" meanwhile), then its figures.
        job = wait(
            lambda: (lambda j: j if j["report"] != "pending" else None)(api.get(f"/v1/fits/{fit_id}").json()),
            120,
            "the report",
        )
        assert job["report"] == "ready" and job["result"]["report"]["state"] == "ready", job["report_error"]
        # The page sees it at its next poll and renders the outcome again: read that one, not the last.
        wait(lambda: d.find_elements(By.ID, "open-report"), what="the ready report on the page")
        rows = wait(lambda: d.find_elements(By.CSS_SELECTOR, "#estimates tbody tr"), what="the estimates")
        assert len(rows) == len(job["result"]["estimates"]) == 9
        estimates = d.find_element(By.ID, "estimates").text
        assert "gain_v" in estimates and "m/s" in estimates and "[" in estimates
        stats = d.find_element(By.ID, "fit-stats").text
        assert "σ_a" in stats and job["result"]["log_likelihood_se"] > 0 and "(Monte Carlo)" in stats
        # The ensemble's fields: the motor noise per channel, the between-network share per parameter
        # (the default has several networks), the goodness of fit.
        motor = job["result"]["motor_noise"]
        assert "σ_v / σ_w" in stats and stats.count("/") >= 2 and motor["action_v"] > 0
        share = (job["result"].get("between_network") or {}).get("share") or {}
        assert bool(share) == (DEFAULT_ALIAS == DEFAULT)
        cells = {
            c.get_attribute("data-between"): c.text
            for c in d.find_elements(By.CSS_SELECTOR, "#estimates td[data-between]")
        }
        assert set(cells) == (set(job["result"]["estimates"]) if share else set())
        assert all(cells[n].endswith("%") for n in share)
        assert cells.get("gain_v", "–") == (f"{round(100 * share['gain_v'])} %" if "gain_v" in share else "–")
        gof = d.find_element(By.ID, "goodness-of-fit").text
        assert "Goodness of fit" in gof and "z = " in gof and job["result"]["goodness_of_fit"]["z"] is not None
        wait(
            lambda: (
                js(
                    "return [...document.querySelectorAll('#figures img')]"
                    ".filter(i => i.complete && i.naturalWidth > 0 && i.src.startsWith('blob:')).length"
                )
                == len(job["result"]["report"]["figures"])
                >= 1
            ),
            30,
            "the report figures",
        )
        page_screenshot(d, "ui-report.png")
        # Polling stopped once the fit finished and its report was built.
        polls = js(f"return window.__calls.filter(u => u === '/v1/fits/{fit_id}').length")
        assert polls >= 2
        time.sleep(2.5)
        assert js(f"return window.__calls.filter(u => u === '/v1/fits/{fit_id}').length") == polls

        # The full HTML report, in a sandboxed frame with its own stylesheet adopted.
        d.find_element(By.ID, "open-report").click()
        frame = wait(lambda: d.find_element(By.ID, "report-frame"), what="the report frame")
        wait(
            lambda: js(
                "const doc = arguments[0].contentDocument; return !!doc && doc.readyState === 'complete' "
                "&& doc.images.length > 0 && [...doc.images].every(i => i.naturalWidth > 0) "
                "&& doc.adoptedStyleSheets.length === 1 && doc.adoptedStyleSheets[0].cssRules.length > 0",
                frame,
            ),
            what="the styled report",
        )

        # Downloads: the beliefs per time step (a job on the worker, followed by the page until
        # ready), then the InferenceData, each offered as a link that saves the file.
        downloads = tmp_path / "downloads"
        downloads.mkdir()
        d.execute_cdp_cmd("Browser.setDownloadBehavior", {"behavior": "allow", "downloadPath": str(downloads)})

        def save(what: str, timeout: float) -> bytes:
            d.find_element(By.ID, f"download-{what}").click()
            link = wait(lambda: d.find_element(By.ID, f"saved-{what}"), timeout, what)
            name = link.get_attribute("download")
            link.click()
            path = downloads / name
            wait(lambda: path.exists() and path.stat().st_size > 0, 30, f"{name} saved")
            return path.read_bytes()

        beliefs = save("beliefs-csv", 120)
        assert (downloads / f"fit-{fit_id}-beliefs.csv").exists()
        header = next(csv.reader(io.StringIO(beliefs.decode())))
        assert header[:4] == ["trial", "step", "believed_px", "believed_py"], header
        assert save("inference-data", 60)[:4] == b"\x89HDF"

        # Start a fit with default options from the list, then cancel it from its page.
        d.get(base + "/ui#/datasets")
        wait(
            lambda: d.find_element(By.CSS_SELECTOR, f"tr[data-dataset='{dataset['id']}'] button.start-fit"),
            what="the start button",
        ).click()
        wait(
            lambda: (
                d.find_elements(By.ID, "fit")
                and d.find_element(By.ID, "fit").get_attribute("data-fit") != fit_id
                and d.find_elements(By.ID, "cancel-fit")
            ),
            what="the new fit",
        )
        second = d.find_element(By.ID, "fit").get_attribute("data-fit")
        defaults = api.get(f"/v1/fits/{second}").json()["options"]
        assert (defaults["particles"], defaults["optimizer"], defaults["starts"]) == (16, "scoring", 3)
        wait(lambda: d.find_element(By.ID, "cancel-fit").click() or True, what="the click on cancel")
        wait(lambda: d.find_element(By.ID, "fit").get_attribute("data-status") == "cancelled", 60, "the cancel")

    # No policy violation along the way (an inline style or script would be one), and signing out forgets the key.
    violations = [e["message"] for e in d.get_log("browser") if "Content Security Policy" in e["message"]]
    assert not violations, violations
    d.find_element(By.ID, "sign-out").click()
    wait(lambda: d.find_elements(By.ID, "api-key"), what="the key form again")
    assert js("return sessionStorage.getItem('irc.apiKey')") is None


def _replicate(b: int, fit_result: dict) -> dict:
    """Replicate b's result as worker.recovery.run_replicate returns it (as in test_recoveries'
    _replicate_result): estimates off θ̂ by b − 0.5 tenths of it, intervals ± 10 % of the estimate,
    so replicates 0 and 1 hold θ̂ and 2 does not."""
    free = fit_result["free"]
    estimates = {k: v * (1 + (b - 0.5) / 10) if k in free else v for k, v in fit_result["estimates"].items()}
    intervals = {k: [estimates[k] * 0.9, estimates[k] * 1.1] for k in free}
    return {"replicate": b, "seed": 1000 + b, "estimates": estimates, "intervals": intervals, "converged": b != 2}


@pytest.mark.browser
def test_a_fit_page_compares_it_and_checks_its_design(browser, served_api_only, tmp_path, simulated_csv):
    """With no worker, fits are marked succeeded by hand and a recovery check's replicates are
    finished by hand and joined here: the page compares two fits (the verdict, by how much, the
    test, a problem as its title and detail) and follows a check to its table and figure."""
    import math

    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select
    from sqlalchemy import select

    from app.db.orm import Job
    from app.db.session import session_factory
    from app.services.jobs import roll_up, settle_family
    from tests.app.api.test_comparisons import _finish, _per_trial, _result
    from tests.app.api.test_cross_validations import _cross_validated, _finish_folds
    from tests.helpers.api import upload
    from tests.helpers.jobs import run_here
    from worker.cross_validation import run_cross_validation
    from worker.recovery import run_recovery

    base, key, log = served_api_only
    d = browser
    wait = waiter(d, log)
    settings = served_settings(tmp_path)
    sessions = session_factory(settings.resolved_database_url)

    def js(script, *args):
        return d.execute_script(script, *args)

    with httpx.Client(base_url=base, headers={"X-API-Key": key}, timeout=30) as api:
        r = upload(api, key, simulated_csv)
        assert r.status_code == 201, r.text
        dataset = r.json()["id"]

        def fit(result: dict | None, **options) -> str:
            r = api.post("/v1/fits", json={"dataset": dataset, "options": options})
            assert r.status_code == 202, r.text
            if result is not None:  # one at a time: queued fits count against the active-jobs quota
                _finish(settings, r.json()["id"], result)
            return r.json()["id"]

        # a: every component free; b: obs_noise_v fixed, worse on every trial (nested, decisively);
        # close: the same, within the Monte Carlo error; old: no per-trial log-likelihoods (422).
        small = _per_trial(1)
        big = [v + 0.4 + 0.2 * math.sin(i) for i, v in enumerate(small)]
        a = fit(_result({}, big))
        b = fit(_result({"obs_noise_v": 0.2}, small), fixed={"obs_noise_v": 0.2})
        close = fit(
            _result({"obs_noise_v": 0.2}, [v - 1.95 / len(big) for v in big], se=0.5), fixed={"obs_noise_v": 0.2}
        )
        old = fit({k: v for k, v in _result({}, _per_trial(5)).items() if k != "per_trial_log_likelihood"})
        queued = fit(None)  # not succeeded: not offered
        # a and b cross-validated on the same folds: a predicts every held-out trial better.
        for fit_id, per_trial in ((a, big), (b, small)):
            assert _cross_validated(api, settings, key, fit_id, per_trial)["status"] == "succeeded"
        other_check = api.post(f"/v1/fits/{b}/recovery", json={"replicates": 2})  # b's: not listed on a's page
        assert other_check.status_code == 202, other_check.text
        expected = api.post("/v1/comparisons", json={"fits": [a, b]}).json()

        d.get(base + "/ui")
        wait(lambda: d.find_element(By.ID, "api-key"), what="the key form")
        js("sessionStorage.setItem('irc.apiKey', arguments[0])", key)
        d.get(base + f"/ui#/fits/{a}")
        wait(lambda: d.find_element(By.ID, "fit").get_attribute("data-status") == "succeeded", what="fit a")

        # Compare with…: the other succeeded fits of the dataset, not this one nor the queued one.
        choices = wait(
            lambda: [o.get_attribute("value") for o in d.find_elements(By.CSS_SELECTOR, "#compare-with option")][1:],
            what="the fits to compare with",
        )
        assert sorted(choices) == sorted([b, close, old]) and a not in choices and queued not in choices

        def compare(other: str, what: str):
            Select(d.find_element(By.ID, "compare-with")).select_by_value(other)
            d.find_element(By.ID, "compare-submit").click()
            return wait(
                lambda: (lambda c: c if c.get_attribute("data-test") else None)(
                    d.find_element(By.CSS_SELECTOR, "#comparison .comparison")
                ),
                what=what,
            )

        # The service answers at once (200); one that answers 202 is followed to its Location, polled
        # until final: played here by the page's fetch, the final answer the service's own.
        js(
            "const real = window.fetch; window.__follow = {polls: 0};"
            "window.fetch = (u, o = {}) => {"
            "  if (String(u) === '/v1/comparisons' && o.method === 'POST') {"
            "    Object.assign(window.__follow, {key: o.headers['Idempotency-Key'], body: o.body, headers: o.headers});"
            "    return Promise.resolve(new Response(JSON.stringify({status: 'queued'}), {status: 202,"
            "      headers: {'Location': '/v1/comparisons/pending', 'Content-Type': 'application/json'}}));"
            "  }"
            "  if (String(u) === '/v1/comparisons/pending') {"
            "    const f = window.__follow;"
            "    if (++f.polls < 2) return Promise.resolve(new Response(JSON.stringify({status: 'running'}),"
            "      {status: 200, headers: {'Content-Type': 'application/json'}}));"
            "    window.fetch = real;"
            "    return real('/v1/comparisons', {method: 'POST', body: f.body, headers: f.headers});"
            "  }"
            "  return real(u, o);"
            "};"
        )
        shown = compare(b, "the comparison with b")
        follow = js("return window.__follow")
        assert follow["polls"] == 2 and re.fullmatch(r"[0-9a-f]{32}", follow["key"]), follow
        assert shown.get_attribute("data-better") == expected["better"] == "a"
        assert shown.get_attribute("data-test") == expected["test"]["test"] == "likelihood-ratio"
        verdict = d.find_element(By.ID, "comparison-verdict").text
        assert verdict.startswith(f"This fit ({a[:8]}) explains the data better")
        assert f"ℓ({a[:8]}) − ℓ({b[:8]}) = {expected['log_likelihood_difference']:.4g} ± " in verdict
        assert f"ΔAIC {expected['aic_difference']:.4g}, ΔBIC {expected['bic_difference']:.4g}" in verdict
        test = d.find_element(By.ID, "comparison-test").text
        assert "likelihood-ratio (nested" in test and f"{expected['test']['statistic']:.4g} ± " in test
        assert re.search(r"df\s+1\b", test) and "p value" in test
        assert not d.find_elements(By.ID, "comparison-mc")  # the data decide this one
        held_out = d.find_element(By.ID, "comparison-cv")
        assert held_out.get_attribute("data-better") == expected["cross_validated"]["better"] == "a"
        assert held_out.text.startswith(f"On held-out trials this fit ({a[:8]}) predicts better (3 folds).")

        compare(close, "the comparison with close")
        wait(lambda: "Monte Carlo error decides" in d.find_element(By.ID, "comparison-mc").text, what="the note")
        assert d.find_element(By.ID, "comparison-cv").text.startswith("Cross-validate both fits")  # close has none
        assert d.find_element(By.CSS_SELECTOR, "#comparison .comparison").get_attribute("data-better") == "a"

        # Cross-validate both from the page: a's split (3 folds, seed 0) is reused, only close is fitted
        # again; the page follows both, then compares again.
        d.find_element(By.ID, "cross-validate-both").click()

        def cross_validations(fit_id: str) -> list[dict]:
            return [x for x in api.get("/v1/cross-validations").json()["items"] if x["fit"] == fit_id]

        (started,) = wait(lambda: cross_validations(close), what="close's cross-validation")
        assert started["options"] == {"fit_id": close, "folds": 3, "seed": 0}
        assert len(cross_validations(a)) == 1

        def progress() -> list[tuple[str, str, str]]:
            lines = d.find_elements(By.CSS_SELECTOR, "#cross-validation-progress .progress-line")
            return [(e.get_attribute("data-fit"), e.get_attribute("data-status"), e.text) for e in lines]

        lines = wait(progress, what="the cross-validations' progress")
        assert [line[:2] for line in lines] == [(a, "succeeded"), (close, "queued")], lines
        assert lines[1][2] == f"Fit {close[:8]}: queued, fold 0 of 3 fitted.", lines
        _finish_folds(settings, started["id"], small, 3, 0)
        assert run_here(settings, started["id"], run_cross_validation) == "succeeded"
        held_out = wait(
            lambda: (lambda e: e if e.get_attribute("data-better") else None)(d.find_element(By.ID, "comparison-cv")),
            what="the held-out comparison with close",
        )
        assert held_out.get_attribute("data-better") == "a"
        assert held_out.text.startswith(f"On held-out trials this fit ({a[:8]}) predicts better (3 folds).")

        Select(d.find_element(By.ID, "compare-with")).select_by_value(old)
        d.find_element(By.ID, "compare-submit").click()
        problem = wait(lambda: d.find_element(By.CSS_SELECTOR, "#comparison .notice.error"), what="the problem").text
        assert problem.startswith("Not comparable: ") and "has no finite per_trial_log_likelihood" in problem

        # Check this design: none of a's yet (b's is filtered out); start one of 3 replicates.
        wait(lambda: "No checks of this fit yet" in d.find_element(By.ID, "recoveries").text, what="no checks")
        replicates = d.find_element(By.ID, "recovery-replicates")
        assert replicates.get_attribute("value") == "20"
        assert (replicates.get_attribute("min"), replicates.get_attribute("max")) == ("2", "100")
        replicates.clear()
        replicates.send_keys("3")
        d.find_element(By.ID, "start-recovery").click()
        check = wait(lambda: d.find_element(By.ID, "recovery").get_attribute("data-recovery"), what="the check")
        checks = "#recovery-list button"  # the list of this fit's checks
        assert wait(lambda: "replicate 0 of 3 fitted" in d.find_element(By.ID, "recovery-progress").text.lower())
        assert d.find_elements(By.ID, "cancel-recovery")
        listed = wait(lambda: [e.get_attribute("data-recovery") for e in d.find_elements(By.CSS_SELECTOR, checks)])
        assert listed == [check] and api.get(f"/v1/recoveries/{check}").json()["fit"] == a

        with sessions() as session:
            rows = session.scalars(select(Job).where(Job.parent_id == check)).all()
            replicas = sorted(rows, key=lambda j: j.options["replicate"])
            fit_result = session.get(Job, a).result
            assert len(replicas) == 3 and fit_result is not None
            replicas[0].status, replicas[0].result = "succeeded", _replicate(0, fit_result)
            session.commit()
            settle_family(session, check)
        wait(
            lambda: "replicate 1 of 3 fitted" in d.find_element(By.ID, "recovery-progress").text.lower(), what="1 of 3"
        )
        with sessions() as session:
            for job in session.scalars(select(Job).where(Job.parent_id == check)).all():
                if job.status != "succeeded":
                    job.status, job.result = "succeeded", _replicate(job.options["replicate"], fit_result)
            session.commit()
            settle_family(session, check)
        assert run_here(settings, check, run_recovery) == "succeeded"

        wait(lambda: d.find_element(By.ID, "recovery").get_attribute("data-status") == "succeeded", what="the join")
        done = api.get(f"/v1/recoveries/{check}").json()["result"]["per_parameter"]
        rows = wait(lambda: d.find_elements(By.CSS_SELECTOR, "#recovery-table tbody tr"), what="the table")
        assert [r.get_attribute("data-parameter") for r in rows] == list(done) and len(done) == len(fit_result["free"])
        held = {
            c.get_attribute("data-held"): c.text
            for c in d.find_elements(By.CSS_SELECTOR, "#recovery-table td[data-held]")
        }
        assert held == {name: "2/3 (67 %)" for name in done}
        gain = d.find_element(By.CSS_SELECTOR, "#recovery-table tr[data-parameter=gain_v]").text
        assert f"{done['gain_v']['bias']:.4g}" in gain and f"{done['gain_v']['spread']:.4g}" in gain
        wait(
            lambda: js(
                "const i = document.querySelector('#recovery-figure img');"
                "return !!i && i.complete && i.naturalWidth > 0 && i.src.startsWith('blob:')"
            ),
            what="the recovery figure",
        )
        assert not d.find_elements(By.ID, "cancel-recovery")
        page_screenshot(d, "ui-compare-recovery.png")

        # A second check, cancelled from the page while it waits for the workers.
        replicates.clear()
        replicates.send_keys("2")
        d.find_element(By.ID, "start-recovery").click()
        wait(lambda: d.find_element(By.ID, "recovery").get_attribute("data-recovery") != check, what="the second check")
        second = d.find_element(By.ID, "recovery").get_attribute("data-recovery")
        wait(lambda: d.find_element(By.ID, "cancel-recovery"), what="its cancel button").click()
        wait(lambda: d.find_element(By.ID, "recovery").get_attribute("data-status") == "cancelled", what="the cancel")
        assert api.get(f"/v1/recoveries/{second}").json()["status"] == "cancelled"
        listed = wait(lambda: [e.get_attribute("data-recovery") for e in d.find_elements(By.CSS_SELECTOR, checks)])
        assert listed == [second, check]

        # A fit in its bootstrap phase: its progress is its replicates' (jobs of their own) rolled up,
        # a step of the phase's own cap, with no iteration of the fit to show.
        replicate_rows = [
            Job(kind="bootstrap-rep", status=status, options={"replicate": i})
            for i, status in enumerate(("succeeded", "running"))
        ]
        with sessions() as session:
            row = session.get(Job, queued)
            row.status, row.progress = "running", roll_up(replicate_rows)
            session.commit()
        d.get(base + f"/ui#/fits/{queued}")
        line = wait(lambda: d.find_element(By.CSS_SELECTOR, "#fit-progress .progress-line").text, what="the bootstrap")
        assert line.startswith("Bootstrap: step 1 of 2") and "iteration" not in line, line
        assert not d.find_elements(By.ID, "fit-iteration")

    violations = [e["message"] for e in d.get_log("browser") if "Content Security Policy" in e["message"]]
    assert not violations, violations


def _number(text: str) -> float:
    """The first number in a cell's text, as the page writes it (fmt: plain or 1.23e-4)."""
    found = re.search(r"-?\d+(?:\.\d+)?(?:e[+-]?\d+)?", text)
    assert found, text
    return float(found.group())


@pytest.mark.browser
def test_a_fit_page_asks_which_trials_next(browser, served_api_only, tmp_path, simulated_csv):
    """With no worker, a fit is marked succeeded by hand (test_design's result, whose goal_radius
    uncertainty lies between the networks) and the design job the page's request starts is run
    here, on a tiny grid (2 × 2 types, 4 trials each, 16 particles): the page shows the job's
    progress while it polls, then per parameter the best type, its interval ratio and the trials
    that would halve the interval (or why none would), and the figure. A bad grid and a failed job
    are shown as their problems; a failed one can be computed again from the page."""
    from selenium.webdriver.common.by import By
    from sqlalchemy import select

    from app.db.orm import Job
    from app.db.session import session_factory
    from tests.app.api.test_design import THETA, _finish
    from tests.helpers.api import upload
    from tests.helpers.jobs import run_here
    from worker.design import run_design

    base, key, log = served_api_only
    d = browser
    wait = waiter(d, log)
    settings = served_settings(tmp_path)
    sessions = session_factory(settings.resolved_database_url)
    grid = "distances=1.5,3.5&bearings=-30,30&per_candidate=4"

    def js(script, *args):
        return d.execute_script(script, *args)

    def jobs(fit_id: str) -> list[tuple[str, str, dict]]:
        with sessions() as session:
            rows = session.scalars(select(Job).where(Job.kind == "design").order_by(Job.created_at)).all()
            return [(j.id, j.status, j.options) for j in rows if j.options["fit_id"] == fit_id]

    def ask(distances: str, bearings: str, per_candidate: str) -> None:
        for field, value in (
            ("design-distances", distances),
            ("design-bearings", bearings),
            ("design-per-candidate", per_candidate),
        ):
            d.find_element(By.ID, field).clear()
            d.find_element(By.ID, field).send_keys(value)
        d.find_element(By.ID, "design-submit").click()

    def progress() -> str:
        return d.find_element(By.ID, "design-progress").text

    with httpx.Client(base_url=base, headers={"X-API-Key": key}, timeout=30) as api:
        r = upload(api, key, simulated_csv)
        assert r.status_code == 201, r.text
        dataset = r.json()["id"]

        def fit(**result) -> str:
            r = api.post("/v1/fits", json={"dataset": dataset, "options": {"seed": 3}})
            assert r.status_code == 202, r.text
            _finish(settings, r.json()["id"], **result)
            return r.json()["id"]

        good = fit()
        bad = fit(estimates={**THETA, "not_a_parameter": 1.0})  # a θ̂ the ensemble cannot take: the job fails

        d.get(base + "/ui")
        wait(lambda: d.find_element(By.ID, "api-key"), what="the key form")
        js("sessionStorage.setItem('irc.apiKey', arguments[0])", key)
        d.get(base + f"/ui#/fits/{good}")
        wait(lambda: d.find_element(By.ID, "fit").get_attribute("data-status") == "succeeded", what="the fit")
        assert wait(lambda: d.find_element(By.ID, "design-per-candidate")).get_attribute("value") == "16"

        # A grid outside the task's targets: the problem, and no job.
        ask("9", "", "4")
        problem = wait(lambda: d.find_element(By.CSS_SELECTOR, "#design .notice.error"), what="the problem").text
        assert problem.startswith("The design could not be computed: Invalid design request: ")
        assert "9 m is outside the task's targets" in problem and jobs(good) == []

        # The tiny grid (a bearing typed with a minus sign): one job, its progress shown while it waits.
        ask("1.5, 3.5", "\u221230, 30", "4")
        wait(lambda: "waiting for a worker" in progress(), what="the queued design")
        [(job, status, options)] = jobs(good)
        assert status == "queued" and (options["distances"], options["bearings_deg"]) == ([1.5, 3.5], [-30.0, 30.0])
        assert (options["per_candidate"], options["particles"]) == (4, 16)
        assert run_here(settings, job, run_design) == "succeeded"

        plan = api.get(f"/v1/fits/{good}/design?{grid}").json()
        rows = wait(lambda: d.find_elements(By.CSS_SELECTOR, "#design-table tbody tr"), 30, "the design table")
        assert [r.get_attribute("data-parameter") for r in rows] == list(plan["per_parameter"]) == list(THETA)
        assert d.find_element(By.ID, "design").get_attribute("data-status") == "ready"
        assert (
            "4 candidate trial types (2 distances × 2 bearings, 4 simulated trials each)"
            in d.find_element(By.ID, "design-summary").text
        )
        for name, per in plan["per_parameter"].items():
            row = d.find_element(By.CSS_SELECTOR, f"#design-table tr[data-parameter={name}]")
            best = row.find_element(By.CSS_SELECTOR, f"td[data-best={name}]").text
            assert best == f"{per['best']['distance']:g} m × {per['best']['bearing_deg']:g}°", (name, best)
            cells = row.find_elements(By.TAG_NAME, "td")
            assert _number(cells[1].text) == pytest.approx(per["best"]["interval_ratio"], rel=1e-2), name
            halve = row.find_element(By.CSS_SELECTOR, f"td[data-halve={name}]").text
            if per["not_reachable_because"] == "too little information":
                assert halve == "not reachable: these trial types carry too little information about it", name
            elif per["trials_to_halve_interval"] is None:
                share = round(100 * per["between_network_share"])
                assert halve == f"not reachable by more trials ({share} % between networks)", (name, halve)
            else:
                assert halve == str(per["trials_to_halve_interval"]), (name, halve)
        goal = d.find_element(By.CSS_SELECTOR, "#design-table td[data-halve=goal_radius]").text
        assert goal.startswith("not reachable by more trials")  # its uncertainty lies between the networks
        wait(
            lambda: js(
                "const i = document.querySelector('#design-figure img');"
                "return !!i && i.complete && i.naturalWidth > 0 && i.src.startsWith('blob:')"
            ),
            what="the design figure",
        )
        page_screenshot(d, "ui-design.png")

        # Asked again, the stored design is answered at once: no second job.
        js("document.getElementById('design-table').dataset.old = '1'")
        d.find_element(By.ID, "design-submit").click()
        wait(
            lambda: (lambda t: t and t[0].get_attribute("data-old") is None)(d.find_elements(By.ID, "design-table")),
            what="the design again",
        )
        assert len(jobs(good)) == 1

        # A failed job is its problem, with a button that computes it again (a new job, polled).
        d.get(base + f"/ui#/fits/{bad}")
        wait(lambda: d.find_element(By.ID, "fit").get_attribute("data-fit") == bad, what="the other fit")
        wait(lambda: d.find_element(By.ID, "design-submit"), what="its design form")
        ask("1.5,3.5", "-30,30", "4")
        wait(lambda: "waiting for a worker" in progress(), what="its queued design")
        [(failing, _, _)] = jobs(bad)
        assert run_here(settings, failing, run_design) == "failed"
        problem = wait(lambda: d.find_element(By.CSS_SELECTOR, "#design .notice.error"), what="the failure").text
        assert problem.startswith("The design could not be computed: ") and "not_a_parameter" in problem
        assert d.find_element(By.ID, "design").get_attribute("data-status") == "failed"
        d.find_element(By.ID, "design-retry").click()
        wait(lambda: "waiting for a worker" in progress(), what="the design computed again")
        assert [(j[0] == failing, j[1]) for j in jobs(bad)] == [(True, "failed"), (False, "queued")]

    violations = [e["message"] for e in d.get_log("browser") if "Content Security Policy" in e["message"]]
    assert not violations, violations


@pytest.mark.browser
def test_a_group_fit_page_follows_its_cells_to_the_population(browser, served_api_only, tmp_path, simulated):
    """With no worker, a group fit of two subjects in two conditions (an effect on goal_radius) has
    its four cells fitted here with the cheap options of test_group_fits, then its join: the list
    and the page follow its cells (with a cancel button), then show the population table, the
    condition effect with its test and the forest plot. A second group fit is cancelled from its page."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select
    from sqlalchemy import select

    from app.db.orm import Job
    from app.db.session import session_factory
    from tests.app.api.test_group_fits import FREE, ROLES, THETA_NAMES, _body, _dataset
    from tests.helpers.api import to_csv, upload
    from tests.helpers.jobs import run_here
    from worker.group import run_cell, run_group_fit

    base, key, log = served_api_only
    d = browser
    wait = waiter(d, log)
    settings = served_settings(tmp_path)
    sessions = session_factory(settings.resolved_database_url)

    def js(script, *args):
        return d.execute_script(script, *args)

    def cells(group_id: str) -> list[str]:
        with sessions() as session:
            rows = session.scalars(select(Job).where(Job.parent_id == group_id)).all()
            return [j.id for j in sorted(rows, key=lambda j: j.options["cell"])]

    def line() -> str:
        return d.find_element(By.ID, "group-progress-line").text.lower()

    with httpx.Client(base_url=base, headers={"X-API-Key": key}, timeout=30) as api:
        dataset = _dataset(api, key, simulated, trials=24, subjects=2, conditions=("dark", "light"))
        r = api.post("/v1/group-fits", json=_body(dataset, effects=["goal_radius"], reference="light"))
        assert r.status_code == 202, r.text
        group = r.json()["id"]

        d.get(base + "/ui")
        wait(lambda: d.find_element(By.ID, "api-key"), what="the key form")
        js("sessionStorage.setItem('irc.apiKey', arguments[0])", key)
        d.get(base + "/ui#/group-fits")
        row = wait(lambda: d.find_element(By.CSS_SELECTOR, f"#group-fits-table tr[data-group-fit='{group}']"))
        assert "queued" in row.text and "0 of 4 cells fitted" in row.text and "goal_radius" in row.text
        assert d.find_element(By.CSS_SELECTOR, "nav a[data-nav=group-fits]").get_attribute("aria-current") == "page"
        row.find_element(By.CSS_SELECTOR, f"a[href='#/group-fits/{group}']").click()
        wait(lambda: d.find_element(By.ID, "group-fit").get_attribute("data-group-fit") == group, what="its page")

        # Its cells, rolled up, while they wait for the workers and as they are fitted.
        wait(lambda: "cell 0 of 4 fitted; waiting for the workers" in line(), what="the queued cells")
        assert d.find_elements(By.ID, "cancel-group-fit")
        listed = wait(
            lambda: [
                [c.text for c in r.find_elements(By.TAG_NAME, "td")][:2]
                for r in d.find_elements(By.CSS_SELECTOR, "#group-cells tbody tr")
            ],
            what="the cells",
        )
        assert listed == [["m0", "dark"], ["m0", "light"], ["m1", "dark"], ["m1", "light"]]
        assert "the others random" in d.find_element(By.ID, "group-meta").text
        jobs = cells(group)
        assert run_here(settings, jobs[0], run_cell) == "succeeded"
        wait(lambda: "cell 1 of 4 fitted" in line(), what="1 of 4")
        assert d.find_element(By.ID, "group-fit").get_attribute("data-status") == "running"
        for job in jobs[1:]:
            assert run_here(settings, job, run_cell) == "succeeded"
        wait(lambda: "joining" in line(), what="the join")
        assert run_here(settings, group, run_group_fit) == "succeeded"

        wait(lambda: d.find_element(By.ID, "group-fit").get_attribute("data-status") == "succeeded", what="the result")
        result = api.get(f"/v1/group-fits/{group}").json()["result"]
        rows = wait(lambda: d.find_elements(By.CSS_SELECTOR, "#population tbody tr"), what="the population")
        assert [r.get_attribute("data-parameter") for r in rows] == list(result["population"])
        assert sorted(result["population"]) == sorted(FREE)
        for name, p in result["population"].items():
            row = d.find_element(By.CSS_SELECTOR, f"#population tr[data-parameter={name}]")
            cells_text = [c.text for c in row.find_elements(By.TAG_NAME, "td")]
            assert cells_text[0] == result["components"][name]["role"] == "random"
            assert _number(cells_text[1]) == pytest.approx(p["mean"], rel=1e-3)
            assert cells_text[2].startswith("[") and _number(cells_text[2]) == pytest.approx(
                p["interval_90"][0], rel=1e-3
            )
            assert _number(cells_text[3]) == pytest.approx(p["spread"], rel=1e-2)
        assert d.find_element(By.CSS_SELECTOR, "#population tr[data-parameter=gain_v]").text.endswith("m/s")
        effect = result["effects"]["goal_radius"]
        shown = d.find_element(By.CSS_SELECTOR, "#effects tr[data-effect=goal_radius][data-condition=dark]").text
        assert "dark against light" in shown
        test = d.find_element(By.CSS_SELECTOR, "#effects td[data-test=goal_radius]").text
        assert test.startswith("p = ") and f"df {effect['test']['df']}" in test
        assert _number(test[4:]) == pytest.approx(effect["test"]["p_value"], rel=1e-2)
        wait(
            lambda: js(
                "const i = document.querySelector('#group-figure img');"
                "return !!i && i.complete && i.naturalWidth > 0 && i.src.startsWith('blob:')"
            ),
            what="the forest plot",
        )
        subjects = d.find_elements(By.CSS_SELECTOR, "#group-subjects tbody tr")
        assert [s.get_attribute("data-subject") for s in subjects] == [s["subject"] for s in result["subjects"]]
        assert not d.find_elements(By.ID, "cancel-group-fit")
        page_screenshot(d, "ui-group-fit.png")

        # A second group fit, cancelled from its page while its cells wait.
        second = api.post("/v1/group-fits", json=_body(dataset)).json()["id"]
        d.get(base + f"/ui#/group-fits/{second}")
        wait(lambda: d.find_element(By.ID, "cancel-group-fit"), what="its cancel button").click()
        wait(lambda: d.find_element(By.ID, "group-fit").get_attribute("data-status") == "cancelled", what="the cancel")
        assert "cancelled" in d.find_element(By.ID, "group-outcome").text
        assert api.get(f"/v1/group-fits/{second}").json()["status"] == "cancelled"
        d.get(base + "/ui#/group-fits")
        wait(lambda: len(d.find_elements(By.CSS_SELECTOR, "#group-fits-table tbody tr")) == 2, what="both listed")

        # A third, started from the page: the dataset's "Group fit…" link opens the form on it (a
        # dataset of one subject has no link); every component fixed is refused with the problem's
        # words, then the roles, a fixed value and an effect go out as the group model.
        single = upload(api, key, to_csv(simulated)).json()["id"]
        plain = _dataset(api, key, simulated, trials=8, subjects=2)  # two subjects, no condition column
        d.get(base + "/ui#/datasets")
        wait(lambda: d.find_element(By.CSS_SELECTOR, f"#datasets-table tr[data-dataset='{single}']"), what="the list")
        assert not d.find_elements(By.CSS_SELECTOR, f"tr[data-dataset='{single}'] a.group-fit-link")
        d.find_element(By.CSS_SELECTOR, f"tr[data-dataset='{dataset}'] a.group-fit-link").click()
        wait(lambda: d.find_element(By.ID, "group-fit-form"), what="the form")
        assert d.find_element(By.ID, "group-fit-start").get_attribute("open") is not None
        assert d.find_element(By.ID, "group-dataset").get_attribute("value") == dataset
        listed = [r.get_attribute("data-parameter") for r in d.find_elements(By.CSS_SELECTOR, "#group-roles tbody tr")]
        assert listed == list(THETA_NAMES)

        def role(name: str, value: str) -> None:
            Select(d.find_element(By.ID, f"role-{name}")).select_by_value(value)

        for name in THETA_NAMES:
            role(name, "fixed")
        assert not d.find_element(By.ID, "effect-goal_radius").is_enabled()
        d.find_element(By.ID, "group-fit-submit").click()
        refusal = wait(lambda: d.find_element(By.CSS_SELECTOR, "#group-fit-form .notice.error"), what="the refusal")
        assert refusal.text.startswith("Group fit refused: ") and "every component is fixed" in refusal.text
        for name in FREE:
            role(name, "random")
        role("gain_w", "shared")
        d.find_element(By.ID, "fixed-action_cost_v").send_keys("0.1")
        d.find_element(By.ID, "effect-goal_radius").click()
        Select(d.find_element(By.ID, "group-dataset")).select_by_value(plain)  # no condition column: no effects
        assert not d.find_element(By.ID, "effect-goal_radius").is_displayed()
        Select(d.find_element(By.ID, "group-dataset")).select_by_value(dataset)
        d.find_element(By.ID, "effect-goal_radius").click()
        page_screenshot(d, "ui-group-fit-form.png")
        d.find_element(By.ID, "group-fit-submit").click()
        wait(lambda: re.fullmatch(r"#/group-fits/[0-9a-f]{32}", js("return location.hash")), what="its page")
        third = js("return location.hash").rsplit("/", 1)[1]
        wait(lambda: d.find_element(By.ID, "group-fit").get_attribute("data-group-fit") == third, what="its page")
        options = api.get(f"/v1/group-fits/{third}").json()["options"]
        assert options["model"]["effects"] == ["goal_radius"]
        assert options["model"]["roles"] == {**ROLES, "gain_w": "shared"}
        assert options["fixed"]["action_cost_v"] == pytest.approx(0.1)
        assert api.post(f"/v1/group-fits/{third}/cancel").status_code == 200

    violations = [e["message"] for e in d.get_log("browser") if "Content Security Policy" in e["message"]]
    assert not violations, violations
