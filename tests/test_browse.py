"""What researchers look at, in a real browser: MLflow's UI (started by auxrl's own ``start_ui``) on a
small recorded grid, its runs page and the parent run's report artifact, in headless Chromium
(Debian's chromium + chromium-driver, installed by scripts/install-chromium when missing).

With ``AUXRL_SCREENSHOTS=DIR`` the screenshots go to DIR. The README's (docs/) are the same checks run
on a real grid's store: ``python -m tests.test_browse --tracking-uri URI --grid NAME --out docs``.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from commands import main as cli
from orchestrator.browse import experiment_links, start_ui, stop_ui
from orchestrator.tracking.views import runs_url
from tests.servers import MlflowServer, free_port
from tests.test_grid import spec_text, write_spec

ROOT = Path(__file__).resolve().parents[1]
PAGE_TIMEOUT_S = 90


@pytest.fixture(scope="module")
def browser():
    setup = subprocess.run([str(ROOT / "scripts" / "install-chromium")], capture_output=True, text=True)
    if setup.returncode != 0:
        pytest.skip(f"no headless Chromium here: {setup.stderr.strip()}")
    pytest.importorskip("selenium.webdriver")
    with chromium() as driver:
        yield driver


@contextlib.contextmanager
def chromium():
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    options = Options()
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1500,950",
                "--hide-scrollbars"):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=options)
    driver.set_page_load_timeout(PAGE_TIMEOUT_S)
    try:
        yield driver
    finally:
        driver.quit()


def wait_for(driver, condition, what: str):
    from selenium.webdriver.support.ui import WebDriverWait

    return WebDriverWait(driver, PAGE_TIMEOUT_S, poll_frequency=0.5).until(condition, message=what)


def close_assistant(driver) -> None:
    """MLflow 3.18 opens its assistant panel on first visit; close it so the page reads as users see it."""
    from selenium.webdriver.common.by import By

    for button in driver.find_elements(By.CSS_SELECTOR, "button[aria-label='Close']"):
        with contextlib.suppress(Exception):  # hidden or detached meanwhile
            button.click()


def check_pages(driver, base: str, experiment_id: str, grid: str, parent_run_id: str, run_names: list[str],
                out: Path) -> None:
    """Load the grid's runs page and its parent run's report/index.html artifact as a user would, check
    that the runs are listed and every report image loaded, and save both pages as screenshots in ``out``."""
    from selenium.webdriver.common.by import By

    driver.get(runs_url(base, experiment_id))
    # MLflow nests the trials under the grid's parent run, collapsed: expand it as a user would.
    def parent_expander(d):
        return [b for c in d.find_elements(By.CSS_SELECTOR, "[role='gridcell']") if grid in c.text.splitlines()
                for b in c.find_elements(By.TAG_NAME, "button")]

    expander = wait_for(driver, parent_expander, "the grid's parent run with its expander")[0]
    close_assistant(driver)
    expander.click()
    wait_for(driver, lambda d: all(n in d.find_element(By.TAG_NAME, "body").text for n in run_names),
             "the runs table lists the grid's runs")
    assert "Runs" in driver.find_element(By.TAG_NAME, "body").text
    out.mkdir(parents=True, exist_ok=True)
    driver.save_screenshot(str(out / "browse_runs.png"))

    driver.get(f"{base}/#/experiments/{experiment_id}/runs/{parent_run_id}/artifacts/report/index.html"
               "?workflowType=machine_learning")
    frame = wait_for(driver, lambda d: d.find_elements(By.TAG_NAME, "iframe"), "the artifact viewer's frame")[0]
    print(f"artifact viewer frame sandbox: {frame.get_attribute('sandbox')!r}")
    driver.switch_to.frame(frame)
    wait_for(driver, lambda d: len(d.find_elements(By.TAG_NAME, "img")) >= 2, "the report's figures")
    widths = wait_for(driver, lambda d: d.execute_script(
        "const imgs = Array.from(document.images);"
        "return imgs.length && imgs.every(i => i.complete && i.naturalWidth > 0) ? imgs.map(i => i.naturalWidth)"
        " : null;"), "every report image loaded")
    assert len(widths) >= 2 and min(widths) >= 600  # curves and efficiency map at 150 dpi
    assert "How to read this" in driver.find_element(By.TAG_NAME, "body").text
    # Inside the viewer's sandboxed blob: frame the page's script made each run link absolute, to this MLflow.
    hrefs = [a.get_attribute("href") or "" for a in driver.find_elements(By.CSS_SELECTOR, "a[data-path]")]
    assert hrefs and all(h.startswith(f"{base}/#/") for h in hrefs), hrefs[:3]
    assert any("/#/compare-runs?" in h and h.endswith("workflowType=machine_learning") for h in hrefs)
    # Each link asks for a tab of its own (MLflow's pages open blank inside the viewer's frame, which has no
    # localStorage). The viewer's sandbox does not let a click open one (probed: no new tab), so the page says
    # where its links work: outside the viewer (docs/browsing.md).
    for a in driver.find_elements(By.CSS_SELECTOR, "a[data-path]"):
        assert (a.get_attribute("target"), a.get_attribute("rel")) == ("_blank", "noopener")
    note = driver.find_element(By.ID, "viewer-note")
    assert note.is_displayed() and "copy its address into a new tab" in note.text
    note.screenshot(str(out / "browse_report_links.png"))  # the note itself, where the viewer shows it
    tabs = list(driver.window_handles)
    next(a for a in driver.find_elements(By.CSS_SELECTOR, "a[data-path]") if a.text == "compare").click()
    time.sleep(2)
    assert driver.window_handles == tabs  # what the note says: the sandbox opens nothing (if MLflow ever allows it,
    # this fails and the note should go)
    driver.switch_to.default_content()
    close_assistant(driver)
    driver.save_screenshot(str(out / "browse_report.png"))


def check_task_view(driver, url: str, runs: list[str], out: Path, name: str = "browse_tasks.png", *,
                    scored: bool = True) -> None:
    """Open a task view (orchestrator.tracking.views) as printed by `auxrl ui`: every seed's run listed flat (not
    nested under the grid's run, which would hide them from the charts), each drawn in its task's colour (its
    ``mlflow.runColor``, the report's) in the first section's score chart and norm-max-vs-SE80 scatter, with the
    per-seed bars in the second (the scatter and bars where the runs were ``scored``: MLflow hides an empty
    chart)."""
    from selenium.webdriver.common.by import By

    driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride",  # the 1600 x 1000
                           {"width": 1600, "height": 1000, "deviceScaleFactor": 1, "mobile": False})
    driver.get(url)
    body = lambda d: d.find_element(By.TAG_NAME, "body").text  # noqa: E731
    wait_for(driver, lambda d: all(r in body(d) for r in runs), "a row per seed's run")
    wait_for(driver, lambda d: "tasks against the baseline, every seed" in body(d), "the task section first")
    if scored:
        wait_for(driver, lambda d: "norm_max_return vs. se80" in body(d), "the scatter of a dot per seed")
    # The score chart's legend names seeds' runs (it may show only its first rows).
    wait_for(driver, lambda d: any(line.split(" (")[0] in runs and line.endswith(")") for line in body(d).splitlines()),
             "a legend entry naming a seed's run")
    text = body(driver)
    assert "Group:" not in text, "a task view's runs are the seeds, not groups"
    assert "SE80 0 = met at step 0" in text  # the scores section says what an SE80 of 0 is
    # The task section comes before MLflow's own ones (the aux/train/time sections, collapsed, and Model metrics).
    assert text.index("tasks against the baseline") < min(text.index(name) for name in ("Model metrics",
                                                                                        "System metrics")), text
    close_assistant(driver)
    time.sleep(2)  # the charts' transitions
    out.mkdir(parents=True, exist_ok=True)
    driver.save_screenshot(str(out / name))


def check_views_menu(driver, runs_page: str, view_name: str, tasks: list[str], out: Path) -> None:
    """Reach the task means view through the runs page's "Views" menu. MLflow 3.18 opens it in table
    mode (its menu navigates to ``runs?viewStateShareKey=ID``, dropping the URL's ``compareRunsMode`` and
    ``workflowType``, and a view's state cannot carry either): the grouped table answers there, a row per task
    with its seed means of the scores, and the "Chart" switch (the second of the two at the top left) opens the
    charts. What docs/browsing.md says, checked."""
    from selenium.webdriver.common.by import By

    body = lambda d: d.find_element(By.TAG_NAME, "body").text  # noqa: E731
    driver.get(runs_page)
    menu = wait_for(driver, lambda d: [b for b in d.find_elements(By.TAG_NAME, "button") if b.text.strip() == "Views"],
                    "the runs page's Views menu")[0]
    close_assistant(driver)
    menu.click()
    wait_for(driver, lambda d: d.find_elements(By.XPATH, f"//*[text()='{view_name}']"),
             "the task view in the menu")[0].click()
    wait_for(driver, lambda d: all(f"Group: {t}" in body(d) for t in tasks), "a row group per task")
    assert "compareRunsMode" not in driver.current_url  # table mode: what the menu opens
    text = body(driver)
    assert "eval/return" in text and "(average)" in text, text  # the score's seed mean per task (norm_max_return
    # and se80 beside it where the grid scored them: this grid's 300 steps leave its baseline degenerate)
    out.mkdir(parents=True, exist_ok=True)
    driver.save_screenshot(str(out / "browse_views_menu.png"))
    chart = driver.find_element(By.CSS_SELECTOR, "input[value='CHART']")
    driver.execute_script("arguments[0].click()", chart)
    wait_for(driver, lambda d: "task means; band: the seeds' min to max" in body(d),
             "the charts after the Chart switch")
    time.sleep(2)
    driver.save_screenshot(str(out / "browse_views_menu_chart.png"))


def test_runs_page_and_report_inside_mlflow(local_ray, browser, tmp_path):
    from orchestrator.driver import submit
    from orchestrator.rules.spec import load_spec

    path = write_spec(tmp_path, spec_text("browse", algos="[td3]", seeds="[0, 1]"))
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    experiment_id = client.create_experiment("browse", artifact_location=str(tmp_path / "artifacts"))
    result = submit(load_spec(path), path.read_text(), tracking_uri=uri, progress=False)
    assert result.finished == 4
    assert cli.main(["report", "browse", "--tracking-uri", uri, "--out", str(tmp_path / "report")]) == 0
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    (link,) = experiment_links(uri, base)  # what `auxrl ui` prints
    assert [label for label, _ in link.views] == ["Pendulum-v1 td3"]
    ui = start_ui(uri, port=port, log_path=str(tmp_path / "ui.log"))
    out = Path(os.environ.get("AUXRL_SCREENSHOTS") or tmp_path)
    try:
        check_pages(browser, base, experiment_id, "browse", result.parent_run_id,
                    ["none s0 td3 Pendulum-v1", "fsp s1 td3 Pendulum-v1"], out)
        scored = any("norm_max_return" in r.data.metrics for r in client.search_runs([experiment_id]))
        seeds = [f"{t} s{s} td3 Pendulum-v1" for t in ("none", "fsp") for s in (0, 1)]
        check_task_view(browser, link.views[0][1], seeds, out, scored=scored)
        check_views_menu(browser, link.url, "auxrl: task means, Pendulum-v1 td3", ["none", "fsp"], out)
    finally:
        stop_ui(ui)


def test_auxrl_ui_runs_without_mlflows_job_runner_and_its_footprint_is_measured(tmp_path):
    """MLflow 3.18's job runner starts 8 huey consumers (about 2 GB here) for GenAI jobs auxrl never uses:
    `auxrl ui` turns it off. Measured: the UI's whole process tree (resident memory), and no huey consumer."""
    import psutil

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    experiment_links(uri, "http://127.0.0.1")  # creates the store, as `auxrl ui` does before it starts the UI
    ui = start_ui(uri, port=free_port(), log_path=str(tmp_path / "ui.log"))
    try:
        tree = [psutil.Process(ui.pid), *psutil.Process(ui.pid).children(recursive=True)]
        commands = [" ".join(p.cmdline()) for p in tree]
        rss = sum(p.memory_info().rss for p in tree) / 2**20
        print(f"auxrl ui: {len(tree)} processes, {rss:.0f} MiB resident")
        assert not any("huey" in c for c in commands), commands
        assert rss < 1024, f"{rss:.0f} MiB over {len(tree)} processes"
    finally:
        stop_ui(ui)

if __name__ == "__main__":
    import argparse

    from orchestrator.tracking.readback import load_experiment

    parser = argparse.ArgumentParser(description="screenshots of a recorded grid's runs page and report in MLflow")
    parser.add_argument("--tracking-uri", required=True)
    parser.add_argument("--grid", required=True)
    parser.add_argument("--out", default="docs")
    args = parser.parse_args()
    record = load_experiment(args.grid, tracking_uri=args.tracking_uri)
    client = MlflowClient(tracking_uri=args.tracking_uri)
    experiment_id = client.get_experiment_by_name(args.grid).experiment_id
    names = [r.info.run_name for r in client.search_runs([experiment_id], "tags.`auxrl.kind` = 'trial'")][:2]
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    link = next(lk for lk in experiment_links(args.tracking_uri, base) if lk.name == args.grid)
    group = record.runs[0]
    seeds = [r.info.run_name for r in client.search_runs([experiment_id], "tags.`auxrl.kind` = 'trial' and "
                                                    f"tags.env = '{group.env}' and tags.algo = '{group.algo}' and "
                                                    f"tags.her = '{str(group.her).lower()}'")]
    ui = start_ui(args.tracking_uri, port=port)
    try:
        with chromium() as driver:
            check_pages(driver, base, experiment_id, args.grid, record.parent_run_id, names, Path(args.out))
            check_task_view(driver, link.views[0][1], seeds[:8], Path(args.out))
        print(f"wrote {args.out}/browse_runs.png, browse_report.png and browse_tasks.png ({link.views[0][0]})")
    finally:
        stop_ui(ui)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_auxrl_ui_stops_its_mlflow_ui_on_sigterm_and_sighup(tmp_path, sig):
    """`auxrl ui` as a real process: once its MLflow UI answers, the signal ends it and the UI with every worker
    (before: SIGTERM left `mlflow ui` running under PID 1, still answering /health)."""
    from orchestrator.cluster.processes import descendants, is_running
    from orchestrator.rules.http import http_ok

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "commands", "ui", "--tracking-uri", uri, "--port", str(port)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        while "MLflow UI on" not in (line := proc.stdout.readline()):  # printed once the UI answers
            assert line, "auxrl ui ended before its UI answered"
        log = Path(line.rsplit("its log, every request: ", 1)[1].rstrip().rstrip(")"))
        for _ in range(3):
            assert http_ok(f"http://127.0.0.1:{port}/health")
        tree = descendants(proc.pid)
        assert len(tree) >= 2  # mlflow ui and its server worker(s)
        proc.send_signal(sig)
        assert proc.wait(timeout=30) == 0
        # The terminal keeps its links in view: every request went to the log, none to the terminal.
        rest = proc.stdout.read()
        assert "GET /" not in rest and "GET /health" in log.read_text(), rest
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and any(is_running(p) for p in tree):
            time.sleep(0.2)
        assert not any(is_running(p) for p in tree)
        assert not http_ok(f"http://127.0.0.1:{port}/health")
    finally:
        if proc.poll() is None:
            proc.kill()


def test_a_login_that_may_only_read_opens_the_views_the_grid_wrote_and_cannot_record(tmp_path, monkeypatch):
    """A shared server where a colleague's login may only read: ``auxrl ui`` lists the task views the grid's
    driver wrote (it cannot write views for groups recorded since, and does not list them), and ``auxrl
    submit`` into that experiment fails in one line saying the login may only read, recording nothing."""
    from mlflow.server.auth.client import AuthServiceClient

    from orchestrator.tracking.store import trial_tags
    from workers.config import TrialConfig

    def login(user: str, password: str) -> None:
        monkeypatch.setenv("MLFLOW_TRACKING_USERNAME", user)
        monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", password)

    with MlflowServer(tmp_path, basic_auth=True) as server:
        uri, admin = server.uri, server.admin
        login(*admin)
        client = MlflowClient(uri)
        experiment_id = client.create_experiment("shared")

        def record(algo: str, aux: str) -> None:
            cfg = TrialConfig(env="Pendulum-v1", algo=algo, aux=aux, seed=0, steps=300)
            client.create_run(experiment_id, tags=trial_tags(cfg))

        for aux in ("none", "fsp"):
            record("td3", aux)
        base = "http://127.0.0.1:5000"
        (written,) = experiment_links(uri, base)  # the admin's auxrl ui (or the grid's driver) writes the views
        assert [label for label, _ in written.views] == ["Pendulum-v1 td3"]
        record("sac", "fsp")
        AuthServiceClient(uri).create_user("reader", "a-readers-password")

        login("reader", "a-readers-password")
        (read,) = experiment_links(uri, base)
        assert read.views == written.views  # the SAC group has no view yet, and this login cannot write one
        assert read.url == written.url

        spec = tmp_path / "spec.yaml"
        spec.write_text("name: shared\ngrid: {env: [Pendulum-v1], algo: [td3], aux: [none], seed: [1]}\n"
                        f"train: {{steps: 300}}\nexecution: {{storage_path: {tmp_path / 'ray'}}}\n")
        done = subprocess.run([sys.executable, "-m", "commands", "submit", str(spec), "--no-progress",
                               "--tracking-uri", uri], capture_output=True, text=True, cwd=tmp_path, timeout=300)
        assert done.returncode == 2, done.stderr[-2000:]
        assert "Traceback" not in done.stderr
        last = done.stderr.strip().splitlines()[-1]
        assert "does not allow this login (reader)" in last and "may only read" in last, last
        login(*admin)
        assert len(client.search_runs([experiment_id])) == 3  # nothing recorded by the reader
