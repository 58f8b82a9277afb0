"""Headless-browser helpers: a private JupyterLab server, Chromium, and what a reader does in Lab.

Imported by the browser tests (``from browser_util import ...``); the fixtures ``jupyter_lab``,
``browser`` and ``lab_page`` become available to a test module that imports them.

Everything waits by polling a condition with a deadline, never by a fixed sleep.  Chromium is
Debian's ``/usr/bin/chromium`` driven by playwright (never ``playwright install``); WebGL runs on
SwiftShader through ANGLE.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import secrets
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

#: The browser: ``$DSM_CHROMIUM`` if set, else the first Chromium or Chrome on the PATH
#: (Debian's package installs ``/usr/bin/chromium``).
CHROMIUM = os.environ.get("DSM_CHROMIUM") or next(
    (found for name in ("chromium", "chromium-browser", "google-chrome") if (found := shutil.which(name))),
    "/usr/bin/chromium",
)
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
#: Set to 1 (as CI does) to turn a missing Chromium into a failure instead of a skip.
REQUIRE_ENV = "DSM_REQUIRE_BROWSER"


def require_chromium():
    """Skip the calling test when Chromium is missing, or fail if ``DSM_REQUIRE_BROWSER=1``."""
    if os.path.exists(CHROMIUM):
        return
    reason = f"{CHROMIUM} not found (install Chromium, e.g. Debian's chromium package, or set DSM_CHROMIUM)"
    if os.environ.get(REQUIRE_ENV) == "1":
        pytest.fail(f"{reason}, and {REQUIRE_ENV}=1 requires the browser tests to run")
    pytest.skip(reason)


def poll(condition, timeout, what, interval=0.1):
    """Call ``condition()`` until it returns something truthy; return that value.

    Raises AssertionError naming ``what`` and the last value seen when ``timeout`` seconds pass.
    """
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what} (last: {value!r})")
        time.sleep(interval)


# ------------------------------------------------------------------------------------------------
# JupyterLab server


@dataclass
class LabServer:
    """A running ``jupyter lab`` on 127.0.0.1 with token authentication."""

    base_url: str
    token: str
    root_dir: Path
    log_path: Path
    process: subprocess.Popen

    def log_tail(self, n_chars=3000) -> str:
        return self.log_path.read_text(errors="replace")[-n_chars:]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_lab(root_dir, work_dir, timeout=60.0) -> LabServer:
    """Start JupyterLab serving ``root_dir``, with all its config and runtime state in ``work_dir``.

    Parameters
    ----------
    root_dir : path
        The server's root (notebooks are opened relative to it).
    work_dir : path
        Holds the Jupyter/IPython config, data and runtime dirs and the server log, so the user's
        own settings are neither read nor touched.
    timeout : float
        Seconds to wait for the server to answer.
    """
    root_dir, work_dir = Path(root_dir), Path(work_dir)
    env = dict(os.environ)
    for var, sub in [
        ("JUPYTER_CONFIG_DIR", "config"),
        ("JUPYTER_DATA_DIR", "data"),
        ("JUPYTER_RUNTIME_DIR", "runtime"),
        ("IPYTHONDIR", "ipython"),
    ]:
        (work_dir / sub).mkdir(parents=True, exist_ok=True)
        env[var] = str(work_dir / sub)
    env["JUPYTER_PLATFORM_DIRS"] = "1"
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    # A fresh config dir would make Lab ask, in a toast, whether to fetch news from the internet.
    page_config = work_dir / "config" / "labconfig" / "page_config.json"
    page_config.parent.mkdir(parents=True, exist_ok=True)
    disabled = {"@jupyterlab/apputils-extension:announcements": True}
    page_config.write_text(json.dumps({"disabledExtensions": disabled}))

    token = secrets.token_hex(16)
    log_path = work_dir / "jupyterlab.log"
    cmd = [
        sys.executable,
        "-m",
        "jupyterlab",
        "--no-browser",
        "--ip=127.0.0.1",
        f"--port={_free_port()}",
        f"--IdentityProvider.token={token}",
        f"--ServerApp.root_dir={root_dir}",
        "--LabApp.expose_app_in_browser=True",
        # No extension manager that could reach PyPI from a test.
        "--LabApp.extension_manager=readonly",
    ]
    if hasattr(os, "geteuid") and os.geteuid() == 0:
        cmd.append("--allow-root")  # CI containers run as root
    with open(log_path, "wb") as log:
        # A session of its own, so that a hung server can be killed together with its kernels.
        process = subprocess.Popen(
            cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=root_dir, start_new_session=True
        )

    def answering():
        if process.poll() is not None:
            raise AssertionError(f"jupyter lab exited with {process.returncode}:\n{log_path.read_text()[-3000:]}")
        # The runtime file names the port actually bound (port_retries may have moved it).
        for info in (work_dir / "runtime").glob("jpserver-*.json"):
            try:
                url = json.loads(info.read_text())["url"].rstrip("/")
            except json.JSONDecodeError:   # the server is still writing it
                return None
            try:
                with urllib.request.urlopen(f"{url}/api/status?token={token}", timeout=2) as reply:
                    if reply.status == 200:
                        return url
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                return None
        return None

    try:
        base_url = poll(answering, timeout, "jupyter lab to answer", interval=0.25)
    except BaseException:
        stop_lab(process)
        raise
    return LabServer(base_url, token, root_dir, log_path, process)


def stop_lab(process, timeout=10.0):
    """Stop a server started by :func:`start_lab` (and its kernels), killing it if it hangs."""
    if isinstance(process, LabServer):
        process = process.process
    if process.poll() is None:
        process.terminate()  # SIGTERM: jupyter_server shuts its kernels down first
        try:
            process.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(timeout)


def start_voila(notebook, work_dir, env=None, timeout=60.0) -> LabServer:
    """Start Voila serving ``notebook`` on 127.0.0.1 with a token, Jupyter's state in ``work_dir``
    (as :func:`start_lab`); ``env`` adds environment variables (the app's ``DSM_APP_RUN``).
    Stop it with :func:`stop_lab`."""
    notebook, work_dir = Path(notebook), Path(work_dir)
    environ = dict(os.environ, **(env or {}))
    for var, sub in [("JUPYTER_CONFIG_DIR", "config"), ("JUPYTER_DATA_DIR", "data"),
                     ("JUPYTER_RUNTIME_DIR", "runtime"), ("IPYTHONDIR", "ipython")]:
        (work_dir / sub).mkdir(parents=True, exist_ok=True)
        environ[var] = str(work_dir / sub)
    environ["JUPYTER_PLATFORM_DIRS"] = "1"
    environ["PATH"] = str(Path(sys.executable).parent) + os.pathsep + environ.get("PATH", "")
    token, port = secrets.token_hex(16), _free_port()
    log_path = work_dir / "voila.log"
    cmd = [sys.executable, "-m", "voila", str(notebook), "--no-browser", "--Voila.ip=127.0.0.1", f"--port={port}",
           f"--token={token}"]
    with open(log_path, "wb") as log:
        process = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=environ, cwd=notebook.parent.parent,
                                   start_new_session=True)

    def answering():
        if process.poll() is not None:
            raise AssertionError(f"voila exited with {process.returncode}:\n{log_path.read_text()[-3000:]}")
        return "is running at" in log_path.read_text(errors="replace")

    try:
        poll(answering, timeout, "voila to start", interval=0.25)
    except BaseException:
        stop_lab(process)
        raise
    return LabServer(f"http://127.0.0.1:{port}", token, notebook.parent, log_path, process)


# ------------------------------------------------------------------------------------------------
# pytest fixtures (import them into a test module to use them)


@pytest.fixture(scope="module")
def jupyter_lab(tmp_path_factory):
    """A JupyterLab server whose root is a fresh temporary folder (``jupyter_lab.root_dir``)."""
    require_chromium()  # a server is only worth starting for a browser to talk to
    work = tmp_path_factory.mktemp("lab")
    root = work / "root"
    root.mkdir()
    server = start_lab(root, work)
    yield server
    stop_lab(server)


@pytest.fixture(scope="module")
def browser():
    """Headless Chromium (skips or fails as :func:`require_chromium` says when it is missing)."""
    require_chromium()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        chromium = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        yield chromium
        chromium.close()


@pytest.fixture
def lab_page(browser):
    """A fresh browser page (own context: no cookies or storage shared between tests)."""
    context = browser.new_context(viewport={"width": 1400, "height": 1000})
    page = context.new_page()
    page.set_default_timeout(30_000)
    yield page
    context.close()


@contextlib.contextmanager
def screenshot_on_failure(page, path, server=None):
    """On an AssertionError or playwright error inside the block, save a screenshot of ``page``
    to ``path`` and re-raise with the path (and the tail of the Lab log) in the message."""
    try:
        yield
    except Exception as err:
        try:
            page.screenshot(path=str(path), full_page=True)
            where = f"screenshot: {path}"
        except Exception as shot_err:  # the page itself may be gone
            where = f"no screenshot ({shot_err})"
        log = "" if server is None else f"\n--- jupyter lab log (tail) ---\n{server.log_tail()}"
        kind = "" if isinstance(err, AssertionError) else f"{type(err).__name__}: "
        raise AssertionError(f"{kind}{err}\n{where}{log}") from err


# ------------------------------------------------------------------------------------------------
# What a reader does in JupyterLab

_KERNEL_STATUS_JS = """() => {
  const w = window.jupyterapp && window.jupyterapp.shell.currentWidget;
  const kernel = w && w.sessionContext && w.sessionContext.session && w.sessionContext.session.kernel;
  return kernel ? kernel.status : null;
}"""

_PROMPTS_JS = """() => Array.from(
  document.querySelectorAll('.jp-NotebookPanel:not(.lm-mod-hidden) .jp-CodeCell .jp-InputPrompt')
).map(p => p.textContent.trim())"""

_ERRORS_JS = """() => Array.from(document.querySelectorAll(
  '.jp-NotebookPanel:not(.lm-mod-hidden) .jp-OutputArea-output[data-mime-type="application/vnd.jupyter.stderr"]'
)).map(e => e.textContent)"""


def kernel_status(page):
    """'idle', 'busy', 'starting', ... of the current notebook's kernel, or None before it exists."""
    return page.evaluate(_KERNEL_STATUS_JS)


def run_notebook_in_lab(page, base_url, token, notebook_path, timeout=120.0, allow_errors=False):
    """Open a notebook in JupyterLab, run all its cells from the Run menu and wait for the end.

    Parameters
    ----------
    page : playwright.sync_api.Page
    base_url : str
        The server's URL, e.g. ``LabServer.base_url``.
    token : str
    notebook_path : str or Path
        Relative to the server's root (or absolute inside it).
    timeout : float
        Seconds for the whole run, kernel start included.
    allow_errors : bool
        Otherwise an error output (a traceback, or anything on stderr) fails the run.

    Returns
    -------
    result : dict
        ``prompts``: the input prompts of the code cells after the run (``["[1]:", ...]``);
        ``stderr``: the text of stderr and error outputs; ``seconds``: time taken.
    """
    start = time.monotonic()
    path = Path(notebook_path)
    rel = path.as_posix() if not path.is_absolute() else path.name
    page.goto(f"{base_url}/lab/tree/{rel}?reset&token={token}")
    page.locator(".jp-NotebookPanel .jp-Notebook").first.wait_for(state="visible", timeout=timeout * 1000)
    poll(lambda: kernel_status(page) == "idle", timeout, "the kernel to start")

    page.locator(".lm-MenuBar-itemLabel", has_text="Run").first.click()
    page.locator(".lm-Menu-itemLabel").get_by_text("Run All Cells", exact=True).click()

    def finished():
        prompts = page.evaluate(_PROMPTS_JS)
        if not prompts or "[*]:" in prompts or kernel_status(page) != "idle":
            return None
        # Lab stops at a cell that raises, leaving the rest unnumbered: done all the same.
        all_ran = all(p[1:-2].isdigit() for p in prompts)
        return prompts if all_ran or page.evaluate(_ERRORS_JS) else None

    remaining = timeout - (time.monotonic() - start)
    prompts = poll(finished, remaining, "all cells to run and the kernel to go idle", interval=0.25)
    stderr = page.evaluate(_ERRORS_JS)
    if stderr and not allow_errors:
        raise AssertionError("the notebook wrote errors:\n" + "\n---\n".join(stderr))
    return {"prompts": prompts, "stderr": stderr, "seconds": time.monotonic() - start}


def widget_canvases(page, expected=None, timeout=30.0):
    """The canvases of the widget views in the notebook's outputs (one per pythreejs Renderer).

    Waits until at least ``expected`` of them are visible (if given); returns a Locator.
    """
    canvases = page.locator(".jp-NotebookPanel:not(.lm-mod-hidden) .jp-OutputArea-output .jupyter-widgets canvas")
    if expected is not None:
        poll(
            lambda: sum(c.is_visible() for c in canvases.all()) >= expected,
            timeout,
            f"{expected} visible widget canvases",
        )
    return canvases


def element_pixels(locator) -> np.ndarray:
    """(h, w, 3) uint8 array: a screenshot of one element as the page shows it."""
    return np.asarray(Image.open(io.BytesIO(locator.screenshot())).convert("RGB"))


def drawn_fraction(pixels, tol=12) -> float:
    """Fraction of pixels that differ (by more than ``tol`` in some channel) from the background,
    taken as the colour of the top-left corner."""
    background = pixels[0, 0].astype(np.int16)
    return float((np.abs(pixels.astype(np.int16) - background) > tol).any(axis=-1).mean())


def wait_for_drawing(locator, min_fraction=0.02, timeout=30.0) -> np.ndarray:
    """Wait until WebGL has drawn something into the canvas; return its pixels."""
    result = {}

    def drawn():
        result["pixels"] = element_pixels(locator)
        result["fraction"] = drawn_fraction(result["pixels"])
        return result["fraction"] >= min_fraction

    poll(drawn, timeout, f"a drawing covering {min_fraction:.0%} of the canvas", interval=0.25)
    return result["pixels"]


def changed_fraction(a, b, tol=24) -> float:
    """Fraction of pixels whose colour differs by more than ``tol`` in some channel."""
    if a.shape != b.shape:
        return 1.0
    return float((np.abs(a.astype(np.int16) - b.astype(np.int16)) > tol).any(axis=-1).mean())


def wait_for_change(locator, before, min_fraction=0.01, timeout=30.0) -> np.ndarray:
    """Wait until at least ``min_fraction`` of the element's pixels differ from ``before``."""
    result = {}

    def changed():
        result["pixels"] = element_pixels(locator)
        return changed_fraction(before, result["pixels"]) >= min_fraction

    poll(changed, timeout, f"{min_fraction:.0%} of the canvas to change", interval=0.25)
    return result["pixels"]


def find_slider(page, label):
    """The ipywidgets slider whose description is ``label`` (a Locator of the slider widget)."""
    slider = page.locator(".jp-NotebookPanel:not(.lm-mod-hidden) .widget-slider").filter(
        has=page.locator(".widget-label").get_by_text(label, exact=True)
    )
    slider.first.wait_for(state="visible")
    return slider.first


def slider_readout(page, label) -> str:
    """The value an ipywidgets slider shows next to its track (a negative one with an ASCII minus:
    the readout's d3-format writes U+2212, which ``float`` refuses)."""
    return find_slider(page, label).locator(".widget-readout").inner_text().strip().replace("\u2212", "-")


def drag_slider(page, label, fraction):
    """Drag the handle of the slider labelled ``label`` with the mouse by ``fraction`` of its track
    (negative: to the left), as a reader would; returns the readout after the drag."""
    slider = find_slider(page, label)
    handle = slider.locator(".noUi-handle")
    track = slider.locator(".noUi-base").bounding_box()
    box = handle.bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + fraction * track["width"], y, steps=8)
    page.mouse.up()
    return slider_readout(page, label)


def press_slider(page, label, key="ArrowRight", times=1):
    """Focus the slider's handle and press ``key`` ``times`` times; returns the readout after."""
    handle = find_slider(page, label).locator(".noUi-handle")
    handle.focus()
    for _ in range(times):
        handle.press(key)
    return slider_readout(page, label)


def _code_cell(page, index):
    cells = page.locator(".jp-NotebookPanel:not(.lm-mod-hidden) .jp-CodeCell")
    return cells.nth(index % cells.count())


def cell_output_text(page, index=-1) -> str:
    """The text of one code cell's outputs (``index`` among the code cells; negative from the end)."""
    return _code_cell(page, index).locator(".jp-OutputArea").inner_text()


def rerun_cell(page, index=-1, timeout=60.0) -> str:
    """Run one code cell of the open notebook again as a reader does (click into it, Ctrl+Enter).

    Parameters
    ----------
    page : playwright.sync_api.Page
    index : int
        Position among the notebook's code cells; negative counts from the end.
    timeout : float
        Seconds for the kernel to run it (after whatever widget messages are queued before it).

    Returns
    -------
    text : str
        The text of the cell's outputs once its prompt shows the new execution count.
    """
    cell = _code_cell(page, index)
    prompt = cell.locator(".jp-InputPrompt")
    before = prompt.inner_text().strip()
    cell.locator(".jp-InputArea-editor").click()
    page.keyboard.press("Control+Enter")  # run in place: no new cell below, the focus stays

    def ran():
        now = prompt.inner_text().strip()
        return now != before and now[1:-2].isdigit() and kernel_status(page) == "idle"

    poll(ran, timeout, f"code cell {index} to run again (its prompt was {before})", interval=0.25)
    return cell_output_text(page, index)
