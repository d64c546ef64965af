"""The dashboard in real browsers (Debian's chromium, and Debian's firefox-esr over WebDriver BiDi, both
driven by Playwright) against a real ``rltrain serve`` with real workers: every assertion is read off
the page, and every test runs in both browsers."""

from __future__ import annotations

import io
import time
from pathlib import Path

import httpx
import pytest
from PIL import Image
from playwright import sync_api as playwright_api

from rltrain_service.db.engine import Database
from rltrain_service.jobs.events import NewEvent, append_events
from tests.factories import add_job, wait_until
from tests.serving import OPERATOR_KEY, module_server, start_server

CHROMIUM = "/usr/bin/chromium"
FIREFOX = "/usr/bin/firefox-esr"
PLAYWRIGHTS_SCREENSHOT_STYLE = "blocked an inline style (style-src-elem)"
AUTH = {"Authorization": f"Bearer {OPERATOR_KEY}"}
FAST = {"RLTRAIN_METRICS_FLUSH_INTERVAL": "0.1", "RLTRAIN_WARM_UP": "false"}

pytestmark = pytest.mark.timeout(240)


server = module_server("serve-dashboard", **FAST)


@pytest.fixture(scope="module")
def http(server):
    with httpx.Client(base_url=f"{server.url}/api/v1", headers=AUTH, timeout=30) as client:
        yield client


@pytest.fixture(scope="module", params=["chromium", "firefox"])
def browser(request):
    executable = CHROMIUM if request.param == "chromium" else FIREFOX
    if not Path(executable).exists():
        pytest.fail(f"{executable} is missing: the README's test command installs Debian's chromium and firefox-esr")
    with playwright_api.sync_playwright() as p:
        if request.param == "chromium":
            launched = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        else:
            # Playwright's own Firefox build cannot be downloaded here; the "moz-firefox" channel drives a
            # stock Firefox over WebDriver BiDi (constraints.txt keeps Playwright to what Firefox 153 speaks).
            launched = p.firefox.launch(executable_path=FIREFOX, channel="moz-firefox")
        yield launched
        launched.close()


@pytest.fixture(scope="module")
def shots(tmp_path_factory) -> Path:
    """Where each page's screenshot goes (the test's output)."""
    return tmp_path_factory.mktemp("screenshots")


@pytest.fixture
def page(browser, server):
    """A fresh tab; at the end, no console error and no uncaught exception may have happened in it."""
    context = browser.new_context(base_url=server.url, viewport={"width": 1280, "height": 900})
    tab = context.new_page()
    problems: list[str] = []
    tab.on("console", lambda message: problems.append(f"console: {message.text}") if message.type == "error" else None)
    tab.on("pageerror", lambda error: problems.append(f"page error: {error}"))
    tab.expected = []  # console messages a test provokes on purpose (a refused wrong key)
    tab.problems = problems
    yield tab
    context.close()
    unexpected = [p for p in problems if not any(e in p for e in tab.expected)]
    assert not unexpected, unexpected


def signed_in(page):
    page.goto("/")
    page.fill("#api-key", OPERATOR_KEY)
    page.click("#sign-in button[type=submit]")
    page.wait_for_selector("#jobs")
    return page


def screenshot(page, shots: Path, name: str) -> None:
    """Save the page's screenshot (named for its browser and page) and check it is not blank: many colours,
    not one."""
    problems = getattr(page, "problems", [])
    before = len(problems)
    data = page.screenshot(full_page=True)
    # In Firefox, Playwright's screenshot adds a <style> of its own, which the page's policy refuses (as it
    # should): that report is Playwright's, not the page's.
    problems[before:] = [p for p in problems[before:] if PLAYWRIGHTS_SCREENSHOT_STYLE not in p]
    (shots / f"{page.context.browser.browser_type.name}-{name}.png").write_bytes(data)
    image = Image.open(io.BytesIO(data)).convert("RGB")
    colours = image.getcolors(maxcolors=1 << 20) or []
    assert len(colours) > 20, f"{name}: the screenshot looks blank ({len(colours)} colours)"
    assert max(n for n, _ in colours) < 0.97 * image.width * image.height


# Waits on the page poll from here (wait_until): Playwright's wait_for_function would evaluate a string
# in the page, which the page's Content-Security-Policy rightly refuses.


def points(page, chart: str = "#chart-return") -> int:
    return int(page.get_attribute(chart, "data-points") or 0)


def submit(http, **spec) -> str:
    response = http.post("/jobs", json=spec)
    assert response.status_code == 201, response.text
    return response.json()["id"]


def wait_for_status(http, job_id: str, status: str, timeout: float = 120) -> dict:
    return wait_until(lambda: (job := http.get(f"/jobs/{job_id}").json())["status"] == status and job, timeout,
                      f"{job_id} {status}")


def test_sign_in_refuses_a_wrong_key_and_takes_the_right_one(page, shots):
    page.goto("/")
    page.wait_for_selector("#sign-in")
    assert page.evaluate("sessionStorage.getItem('rltrain.key')") is None
    page.expected = ["status of 401 (Unauthorized)"]  # the browser logs the refusal of the wrong key
    page.fill("#api-key", "rlt_not-a-key-anyone-ever-issued-0000000000")
    page.click("#sign-in button[type=submit]")
    wait_until(lambda: "not accepted" in page.inner_text("#sign-in-error"), 10, "the wrong key's message")
    screenshot(page, shots, "sign-in")
    page.fill("#api-key", OPERATOR_KEY)
    page.click("#sign-in button[type=submit]")
    page.wait_for_selector("#jobs")
    assert page.evaluate("sessionStorage.getItem('rltrain.key')") == OPERATOR_KEY
    assert OPERATOR_KEY not in page.url
    # The page itself is served with a policy that allows no inline script and no other origin.
    headers = httpx.get(page.url.split("#")[0]).headers
    policy = headers["content-security-policy"]
    assert "script-src 'self'" in policy and "unsafe-inline" not in policy and "default-src 'none'" in policy


def test_the_jobs_list_shows_a_job_and_its_status_changes_live(page, http, shots):
    signed_in(page)
    job_id = submit(http, agent="ppo", env="CartPole-v1", total_timesteps=150_000, seed=3)
    row = f"tr[data-job-id='{job_id}']"
    page.wait_for_selector(f"{row} .status-running", timeout=60_000)
    page.wait_for_selector(f"{row} .status-succeeded", timeout=120_000)  # no reload in between
    assert page.locator(f"{row} td").nth(3).inner_text() == "ppo"
    screenshot(page, shots, "jobs")


def test_a_running_ppo_jobs_chart_gains_points_and_ends_with_every_metric(page, http, shots):
    signed_in(page)
    job_id = submit(http, agent="ppo", env="CartPole-v1", total_timesteps=150_000, seed=1,
                    eval={"every_timesteps": 25_000, "episodes": 5})
    wait_for_status(http, job_id, "running")
    page.goto(f"/#/jobs/{job_id}")
    chart = page.locator("#chart-return")
    chart.wait_for()
    wait_until(lambda: points(page) > 0, 60, "the chart's first points")
    first = points(page)
    wait_until(lambda: points(page) > first, 60, "a new point")
    assert http.get(f"/jobs/{job_id}").json()["status"] == "running"  # it grew while the job trained
    page.wait_for_selector("#job-status[data-status='succeeded']", timeout=120_000)
    episodes = http.get(f"/jobs/{job_id}/metrics", params={"kind": "episode", "limit": 5000}).json()["data"]
    wait_until(lambda: points(page) == len(episodes), 10, f"{len(episodes)} points")
    assert page.locator("#chart-eval").count() == 1 and page.locator("#chart-pg_loss").count() == 1
    screenshot(page, shots, "job")


def test_the_gridworld_arrows_are_the_policys_greedy_actions(page, http, shots):
    signed_in(page)
    job_id = submit(http, agent="q_learning", env="GridWorld-v0", total_episodes=300, seed=0)
    wait_for_status(http, job_id, "succeeded")
    table = http.get(f"/jobs/{job_id}/policy").json()
    page.goto(f"/#/jobs/{job_id}")
    page.wait_for_selector("#policy-grid .cell")
    cells = page.locator("#policy-grid .cell")
    drawn = {int(cells.nth(i).get_attribute("data-state")): cells.nth(i).get_attribute("data-action")
             for i in range(cells.count())}
    assert len(drawn) == len(table["greedy_actions"]) == 16
    for state, action in enumerate(table["greedy_actions"]):
        assert drawn[state] == ("goal" if state == 15 else str(action))
    screenshot(page, shots, "gridworld")


def test_the_submit_form_shows_a_422_beside_its_field_then_creates_the_job(page, http, shots):
    signed_in(page)
    page.goto("/#/submit")
    page.wait_for_selector("#submit-form")
    page.select_option("#submit-agent", "ppo")
    page.select_option("#submit-env", "CartPole-v1")
    page.expected = ["status of 422 (Unprocessable Entity)"]  # the browser logs the refused submission
    page.fill("#hp-learning_rate", "-1")
    page.click("#submit-button")
    slot = page.locator(".field-error[data-field='hyperparameters.learning_rate']")
    wait_until(lambda: slot.inner_text() != "", 10, "the 422 beside the field")
    assert "greater than 0" in slot.inner_text()
    screenshot(page, shots, "submit")
    page.fill("#hp-learning_rate", "0.002")
    page.fill("#submit-total_timesteps", "")  # Playwright's fill appends to a number input's value in Firefox
    page.fill("#submit-total_timesteps", "3000")
    page.click("#submit-button")
    # read from the page: a hash change is no load, and Playwright's page.url misses it in Firefox
    wait_until(lambda: page.evaluate("location.hash").startswith("#/jobs/job_"), 30, "the new job's page")
    job_id = page.evaluate("location.hash").rsplit("/", 1)[1]
    job = http.get(f"/jobs/{job_id}").json()
    assert job["hyperparameters"]["learning_rate"] == 0.002 and job["total_timesteps"] == 3000


def test_cancel_from_the_page_cancels_the_job(page, http):
    signed_in(page)
    job_id = submit(http, agent="ppo", env="CartPole-v1", total_timesteps=2_000_000, seed=5)
    wait_for_status(http, job_id, "running")
    page.goto(f"/#/jobs/{job_id}")
    page.wait_for_selector("#job-status[data-status='running']")
    page.click("#job-cancel")
    page.wait_for_selector("#job-status[data-status='cancelled']", timeout=60_000)
    assert http.get(f"/jobs/{job_id}").json()["status"] == "cancelled"


#: How soon the 200k-point job's chart must be drawn: issue 12's target.
PAGE_LOAD_SECONDS = 1.0


def test_a_200k_point_job_loads_in_under_a_second(page, http, server):
    signed_in(page)
    job_id = submit(http, agent="q_learning", env="GridWorld-v0", total_episodes=5, seed=0)
    wait_for_status(http, job_id, "succeeded")
    db = Database(server.database_url)
    try:
        with db.write() as session:
            for start in range(0, 200_000, 20_000):
                append_events(session, job_id, [
                    NewEvent("metric", {"values": {"return": float(i % 101), "length": 5.0}}, kind="episode",
                             timestep=1_000 + i * 5, episode=10 + i) for i in range(start, start + 20_000)])
    finally:
        db.dispose()
    page.goto("/#/jobs")  # the app is loaded; what is timed is opening the job's page
    drawn = "#chart-return[data-downsampled='true'][data-points='2000']"
    # In the page: from the navigation to the chart holding its 2,000 buckets, by the page's own clock
    # (Playwright notices the change later: up to 0.5 s later in Firefox over WebDriver BiDi).
    page.evaluate("""({ drawn, hash }) => {
        window.chartDrawnAfter = null;
        const started = performance.now();
        new MutationObserver((_, observer) => {
            if (document.querySelector(drawn)) {
                window.chartDrawnAfter = (performance.now() - started) / 1000;
                observer.disconnect();
            }
        }).observe(document.body, { subtree: true, childList: true, attributes: true });
        location.hash = hash;
    }""", {"drawn": drawn, "hash": f"#/jobs/{job_id}"})
    started = time.perf_counter()
    page.wait_for_selector(drawn)
    observed = time.perf_counter() - started
    in_page = page.evaluate("window.chartDrawnAfter")
    print(f"the job page drew 200k points in {in_page:.2f} s (Playwright saw it after {observed:.2f} s)")
    # Issue 12 asks for under 1 s. Measured: twelfth session 0.42-0.89 s in the page and up to 1.36 s by
    # Playwright's clock (GET /series read 200k event rows: 0.35 s); thirteenth, with the series read
    # from its packed chunks (jobs/metric_chunks.py), 0.13-0.17 s in the page, 0.22-0.27 s seen by
    # Playwright (Chromium and Firefox): the target holds on both clocks with a margin of ~4x.
    assert in_page < PAGE_LOAD_SECONDS, f"the job page took {in_page:.2f} s to draw 200k points"
    assert observed < PAGE_LOAD_SECONDS, f"Playwright saw the 200k-point chart after {observed:.2f} s"


def test_a_job_with_many_log_lines_lists_the_newest_and_says_how_many_it_left_out(page, http, server):
    signed_in(page)
    job_id = submit(http, agent="q_learning", env="GridWorld-v0", total_episodes=5, seed=0)
    wait_for_status(http, job_id, "succeeded")
    db = Database(server.database_url)
    try:
        with db.write() as session:
            append_events(session, job_id, [NewEvent("log", {"level": "info", "message": f"line {i}"})
                                            for i in range(6_000)])
    finally:
        db.dispose()
    page.goto(f"/#/jobs/{job_id}")
    page.wait_for_selector("#job-log-skipped")
    stored = sum(1 for e in _all_events(http, job_id, "log"))
    assert stored >= 6_000
    assert page.inner_text("#job-log-skipped").startswith(f"{stored - 5_000} older log lines are not shown")
    assert page.locator("#job-log li").count() == 5_000
    assert page.locator("#job-log li").last.inner_text() == "info: line 5999"
    # the status history is whole
    assert "succeeded" in page.inner_text("body")


def test_a_job_that_waits_for_room_says_why_on_its_page_and_in_the_list(page, http, server):
    signed_in(page)
    db = Database(server.database_url)
    try:  # stored directly: the API refuses what no running worker could ever place
        job_id = add_job(db, owner="operator", resources={"num_cpus": 64}).id
    finally:
        db.dispose()
    try:
        wait_until(lambda: http.get(f"/jobs/{job_id}").json()["queued_reason"], 30, "the claim's reason")
        page.goto(f"/#/jobs/{job_id}")
        wait_until(lambda: "64 CPUs" in page.inner_text("#job-waiting"), 10, "the reason on the job's page")
        assert page.inner_text("#job-waiting").startswith("Waiting: ")
        assert "64 CPUs, device auto" in page.inner_text("#job-summary")
        page.goto("/#/jobs")
        hint = page.locator(f"tr[data-job-id='{job_id}'] .waiting")
        hint.wait_for()
        assert "64 CPUs" in hint.get_attribute("title")
    finally:
        http.post(f"/jobs/{job_id}/cancel")


def test_leaving_a_job_page_while_its_socket_connects_is_no_error(page, http, server):
    """Leaving a live job's page at once (its events socket still connecting) closes that socket without
    an error: Firefox reports a socket closed while it connects as a connection it could not establish."""
    signed_in(page)
    db = Database(server.database_url)
    try:  # a job that stays queued, so its page follows it live
        job_id = add_job(db, owner="operator", resources={"num_cpus": 64}).id
    finally:
        db.dispose()
    try:
        # The tightest case, in the page: a socket closed right after it was opened, still connecting.
        page.evaluate("""async (jobId) => {
            const api = await import('/static/api.js');
            for (let i = 0; i < 5; i++) api.followEvents(jobId, 0, () => {}, () => {})();
            await new Promise((resolve) => setTimeout(resolve, 500));
        }""", job_id)
        for pause in (0.0, 0.01, 0.05):  # and through the page, as a user leaving at once would
            page.goto(f"/#/jobs/{job_id}")
            page.wait_for_selector("#job-status[data-status='queued']")
            time.sleep(pause)
            page.goto("/#/jobs")
            page.wait_for_selector("#jobs")
    finally:
        http.post(f"/jobs/{job_id}/cancel")


def _all_events(http, job_id: str, type_: str):
    after = 0
    while after is not None:
        reply = http.get(f"/jobs/{job_id}/events", params={"after": after, "limit": 5000, "type": type_}).json()
        yield from reply["data"]
        after = reply["next_after"]


def test_compare_overlays_jobs_and_a_group_and_a_sweep_have_their_pages(page, http, shots):
    signed_in(page)
    group = http.post("/groups", json={"job": {"agent": "q_learning", "env": "GridWorld-v0", "total_episodes": 150,
                                               "eval": {"every_timesteps": 300, "episodes": 3}},
                                       "seeds": [0, 1, 2]}).json()
    for job_id in group["job_ids"]:
        wait_for_status(http, job_id, "succeeded")
    # Compare two of its jobs from the list.
    page.goto("/#/jobs")
    for job_id in group["job_ids"][:2]:
        page.check(f"tr[data-job-id='{job_id}'] input[type=checkbox]")
    page.click("#compare")
    page.wait_for_selector("#chart-compare[data-lines='2']")
    screenshot(page, shots, "compare")
    # The metric is picked from what the jobs report of the chosen kind, not typed in.
    page.wait_for_selector("#compare-metric[data-loaded='episode']")
    assert {"return", "length"} <= set(page.locator("#compare-metric option").all_inner_texts())
    page.select_option("#compare-kind", "eval")
    page.wait_for_selector("#compare-metric[data-loaded='eval']")
    assert "eval_return_mean" in page.locator("#compare-metric option").all_inner_texts()
    page.select_option("#compare-metric", "eval_return_mean")
    page.click("#compare-kind ~ button[type=submit]")
    wait_until(lambda: "eval_return_mean (eval)" in page.inner_text("h1"), 10, "the eval comparison")
    page.wait_for_selector("#chart-compare[data-lines='2']")
    # The group: IQM, its band's two edges and the mean, and each seed thin behind.
    page.goto(f"/#/groups/{group['id']}")
    page.wait_for_selector("#chart-group[data-lines='7']")
    assert page.locator("#group-seeds tbody tr").count() == 3
    screenshot(page, shots, "group")
    sweep = http.post("/sweeps", json={
        "job": {"agent": "q_learning", "env": "GridWorld-v0", "total_episodes": 100, "eval": {"every_timesteps": 300}},
        "space": {"learning_rate": {"type": "float", "low": 0.05, "high": 0.5}}, "method": "random", "n_trials": 2,
        "n_seeds": 1, "max_concurrent": 2}).json()
    wait_until(lambda: http.get(f"/sweeps/{sweep['id']}").json()["status"] == "finished", 120, "the sweep")
    page.goto(f"/#/sweeps/{sweep['id']}")
    page.wait_for_selector("#sweep-trials tbody tr")
    assert page.locator("#sweep-trials tbody tr").count() == 2
    page.wait_for_selector("#chart-sweep-learning_rate")
    screenshot(page, shots, "sweep")


def test_smoothing_is_tensorboards_debiased_moving_average(page, server):
    page.goto("/")
    values = [1.0, 5.0, float("nan"), 2.0, 8.0, -3.0, 4.0]
    got = page.evaluate("""async (values) => {
        const { smooth, Smoother } = await import('/static/smoothing.js');
        const running = new Smoother(0.6);
        return { all: smooth(values, 0.6).map(String), live: values.map((v) => String(running.next(v))),
                 raw: smooth(values, 0).map(String) };
    }""", values)
    last, gathered, want = 0.0, 0.0, []
    for y in values:  # TensorBoard's smoothing, written out
        if y != y:
            want.append("NaN")
            continue
        last = last * 0.6 + 0.4 * y
        gathered = gathered * 0.6 + 0.4
        want.append(last / gathered)
    assert len(got["all"]) == len(want)
    for shown, expected in zip(got["all"], want, strict=True):
        assert shown == "NaN" if expected == "NaN" else float(shown) == pytest.approx(expected, rel=1e-12)
    assert got["live"] == got["all"]
    assert [float(v) for v in got["raw"] if v != "NaN"] == [v for v in values if v == v]  # weight 0: the data
    assert got["raw"][2] == "NaN"


def test_a_phone_in_the_dark_gets_the_dark_theme_and_a_usable_page(browser, server, shots):
    if browser.browser_type.name == "firefox":
        # Playwright cannot emulate the colour scheme in Firefox 153 over BiDi; Firefox's own preference
        # makes the page see a dark system theme instead.
        browser = browser.browser_type.launch(executable_path=FIREFOX, channel="moz-firefox", firefox_user_prefs={
            "layout.css.prefers-color-scheme.content-override": 0})
        context = browser.new_context(base_url=server.url, viewport={"width": 390, "height": 844})
    else:
        context = browser.new_context(base_url=server.url, viewport={"width": 390, "height": 844},
                                      color_scheme="dark", is_mobile=True)
    tab = context.new_page()
    problems: list[str] = []
    tab.on("pageerror", lambda error: problems.append(str(error)))
    tab.problems = problems
    tab.goto("/")
    tab.fill("#api-key", OPERATOR_KEY)
    tab.keyboard.press("Enter")  # the form works from the keyboard
    tab.wait_for_selector("#jobs")
    assert tab.evaluate("getComputedStyle(document.body).backgroundColor") == "rgb(11, 17, 32)"
    assert tab.evaluate("document.documentElement.scrollWidth") <= 390 + 1  # the table scrolls inside its box
    screenshot(tab, shots, "jobs-phone-dark")
    context.close()
    if browser.browser_type.name == "firefox":
        browser.close()  # the one launched here
    assert not problems, problems


def test_no_auth_on_loopback_needs_no_key(browser, tmp_path):
    open_server = start_server(tmp_path, workers=1, RLTRAIN_AUTH="false", **FAST)
    try:
        context = browser.new_context(base_url=open_server.url)
        tab = context.new_page()
        tab.goto("/")
        tab.wait_for_selector("#jobs")
        assert tab.locator("#sign-in").count() == 0 and tab.locator("#sign-out").is_hidden()
        context.close()
    finally:
        open_server.stop()
