"""Widget lessons in a real JupyterLab, driven by headless Chromium (issues 9, 18).

JupyterLab serves a copy of a lesson from a temporary folder (token off, smoke budget);
Chromium runs all its cells. In lesson 03 the test moves one of the crop explorer's sliders,
in lesson 01 it presses the episode player's Play button, and checks that the displayed
image changed and that no cell errored. A screenshot of the page is
saved in the test's temporary folder. `.ci/run` installs Chromium (Debian's `chromium`);
playwright comes with the `dev` extra.
"""
import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LESSON = "03_augmentation_and_cnn.ipynb"
PLAYER_LESSON = "01_pixels_env.ipynb"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# No network here: without the background-networking flags Chromium keeps dialling out.
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_lab(folder: Path, port: int) -> subprocess.Popen:
    """JupyterLab on `folder`, no token, the lessons' kernel at the smoke budget."""
    state = folder.parent / "jupyter"
    env = dict(os.environ, MINIVITRL_BUDGET="smoke", JUPYTER_CONFIG_DIR=str(state / "config"),
               JUPYTER_RUNTIME_DIR=str(state / "runtime"),
               PYTHONPATH=os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]))
    cmd = [sys.executable, "-m", "jupyterlab", "--no-browser", f"--port={port}", "--ServerApp.ip=127.0.0.1",
           "--IdentityProvider.token=", "--ServerApp.disable_check_xsrf=True", "--allow-root",
           f"--ServerApp.root_dir={folder}", "--LabApp.expose_app_in_browser=True",
           f"--LabApp.workspaces_dir={state / 'workspaces'}", f"--LabApp.user_settings_dir={state / 'settings'}"]
    log = open(folder.parent / "jupyterlab.log", "w")
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.time() + 90
    while time.time() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"JupyterLab exited: {(folder.parent / 'jupyterlab.log').read_text()[-2000:]}")
        try:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/api/status", timeout=2)
            return proc
        except OSError:
            time.sleep(0.5)
    stop(proc, folder)
    raise RuntimeError("JupyterLab did not answer within 90 s")


def stop(proc: subprocess.Popen, folder: Path) -> None:
    """Stop the server we started (SIGTERM: it shuts its kernels down), then any kernel of
    this server still running: kernels run in sessions of their own, found by their
    connection files in this test's runtime folder."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=60)
    except ProcessLookupError:
        pass
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
    runtime = str(folder.parent / "jupyter" / "runtime").encode()
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            if runtime in cmdline.read_bytes():
                os.kill(int(cmdline.parent.name), signal.SIGKILL)
        except OSError:  # gone meanwhile
            pass


RUN_ALL = """async (seconds) => {
  const runAll = async () => {
    const app = window.jupyterapp;
    await app.restored;
    let panel = null;
    for (let i = 0; i < 600 && !(panel && panel.sessionContext); i++) {
      panel = app.shell.currentWidget;
      await new Promise(r => setTimeout(r, 100));
    }
    await panel.context.ready;
    await panel.sessionContext.ready;
    await app.commands.execute('notebook:run-all-cells');
    while (panel.sessionContext.session.kernel.status !== 'idle') await new Promise(r => setTimeout(r, 200));
    return JSON.stringify(panel.content.model.toJSON());
  };
  const late = new Promise((_, fail) => setTimeout(() => fail(new Error(`cells still running after ${seconds} s`)), seconds * 1000));
  return Promise.race([late, runAll()]);
}"""


def launch(playwright, profile: Path):
    return playwright.chromium.launch_persistent_context(
        str(profile), executable_path=CHROMIUM, headless=True, args=FLAGS,
        viewport={"width": 1280, "height": 1000})


def run_lesson(page, port: int, name: str, seconds: int = 300) -> dict:
    """Open `name` in JupyterLab, run all its cells; return the notebook as nbformat JSON."""
    page.goto(f"http://127.0.0.1:{port}/lab/tree/{name}")
    page.wait_for_function("window.jupyterapp !== undefined", timeout=60_000)
    return json.loads(page.evaluate(RUN_ALL, seconds))


def dismiss_news(page) -> None:
    """Answer JupyterLab's "notified about news?" toast, which would cover part of the page."""
    try:
        page.get_by_role("button", name="No", exact=True).first.click(timeout=2_000)
    except Exception:  # not shown (yet): nothing covers the page
        pass


def errors(notebook: dict) -> list[str]:
    return [f"cell {i}: {o.get('ename')}: {o.get('evalue')}" for i, c in enumerate(notebook["cells"])
            for o in c.get("outputs", []) if o["output_type"] == "error"]


@contextlib.contextmanager
def lesson_in_lab(tmp_path, lesson: str):
    """A copy of `lesson` open in JupyterLab in headless Chromium with all its cells run
    (no cell errored, every code cell ran): yields the page; the server stops after."""
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install -e '.[dev]')")
    if CHROMIUM is None:
        pytest.skip("no chromium on PATH (Debian: apt-get install chromium; .ci/run installs it)")
    folder = tmp_path / "lab"
    folder.mkdir()
    shutil.copy(ROOT / "notebooks" / lesson, folder / lesson)
    port = free_port()
    server = start_lab(folder, port)
    try:
        with sync_api.sync_playwright() as p:
            browser = launch(p, tmp_path / "profile")
            page = browser.new_page()
            page.set_default_timeout(60_000)
            notebook = run_lesson(page, port, lesson)
            code = [c for c in notebook["cells"] if c["cell_type"] == "code"]
            assert errors(notebook) == []
            assert all(c["execution_count"] for c in code), "a cell did not run"
            dismiss_news(page)
            yield page
            assert errors(json.loads(page.evaluate(
                "JSON.stringify(window.jupyterapp.shell.currentWidget.content.model.toJSON())"))) == []
            browser.close()
    finally:
        stop(server, folder)


def test_widget_lesson_runs_and_its_slider_redraws_the_image(tmp_path):
    with lesson_in_lab(tmp_path, LESSON) as page:
        image = page.locator("img.widget-image").first   # the crop explorer's figure
        image.scroll_into_view_if_needed()
        page.wait_for_function("document.querySelector('img.widget-image').naturalWidth > 0")
        before_src, before = image.get_attribute("src"), image.screenshot()
        readout = page.locator(".widget-slider .widget-readout").first
        value = readout.inner_text()
        handle = page.locator(".widget-slider .noUi-handle").first
        box = handle.bounding_box()
        page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
        page.mouse.down()
        page.mouse.move(box["x"] + 120, box["y"] + box["height"] / 2, steps=8)
        page.mouse.up()
        page.wait_for_function(f"document.querySelector('img.widget-image').src !== {json.dumps(before_src)}",
                               timeout=30_000)
        time.sleep(0.5)
        after = image.screenshot()
        page.screenshot(path=str(tmp_path / "jupyterlab.png"), full_page=False)
        assert readout.inner_text() != value, "the slider did not move"
        assert after != before, "the image was replaced by an identical one"
    assert (tmp_path / "jupyterlab.png").stat().st_size > 10_000


def test_the_episode_player_plays_when_play_is_pressed(tmp_path):
    """Lesson 01's player: pressing Play moves the step slider at the control rate and the
    kernel redraws the frame (issue 18)."""
    with lesson_in_lab(tmp_path, PLAYER_LESSON) as page:
        player = page.locator(".widget-vbox:has(.widget-play)").last
        player.scroll_into_view_if_needed()
        image = player.locator("img.widget-image").first
        readout = player.locator(".widget-slider .widget-readout").first
        assert readout.inner_text() == "0"
        before_src = image.get_attribute("src")
        player.locator(".widget-play button").first.click()           # the play button
        page.wait_for_function("([el, src]) => el.src !== src", arg=[image.element_handle(), before_src],
                               timeout=30_000)
        time.sleep(1.0)                                                 # ~12 steps at 80 ms a step
        assert int(readout.inner_text()) >= 2, "the player did not advance"
        assert image.get_attribute("src") != before_src, "the frame did not change"
        page.screenshot(path=str(tmp_path / "player.png"), full_page=False)
