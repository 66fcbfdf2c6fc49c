"""Real-browser test of notebook 08: JupyterLab + Debian's Chromium driven by Playwright.

The test starts a JupyterLab server on 127.0.0.1 (free port, token, fresh
workspaces/settings/config directories in tmp, a copy of ``notebooks/`` so nothing
is written into the repository), opens ``08_interactive_lab.ipynb``, runs all cells,
then, as a user would:

1. drags the slider of pixel (0, 0) with the mouse and checks in the kernel that
   the panel saw the new value and that the predicted surface data changed;
2. paints three cells of the target canvas (checked in the kernel);
3. presses *Actuate* and checks in the kernel that the virtual device received the
   frame (frame counter, the device's step counter and its pixel voltages).

The kernel is queried through the lab's own session (``requestExecute``), the
same channel the notebook uses. Screenshots go to ``test-output/browser/``
(git-ignored). Chromium missing -> the test fails (it does not skip).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
NOTEBOOK = "08_interactive_lab.ipynb"
OUT = ROOT / "test-output" / "browser"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


@pytest.fixture
def lab_server(tmp_path):
    """A JupyterLab server on a copy of notebooks/; yields (base_url, token, notebook dir)."""
    nbdir = tmp_path / "notebooks"
    shutil.copytree(ROOT / "notebooks", nbdir, ignore=shutil.ignore_patterns(".ipynb_checkpoints"))
    cfg, settings, ws = tmp_path / "config", tmp_path / "settings", tmp_path / "workspaces"
    # no build-check dialog, no news / update prompts, every cell rendered (no windowing)
    _write_json(cfg / "labconfig" / "page_config.json", {"buildCheck": False, "buildAvailable": False})
    _write_json(settings / "@jupyterlab" / "apputils-extension" / "notification.jupyterlab-settings",
                {"fetchNews": "false", "checkForUpdates": False})
    _write_json(settings / "@jupyterlab" / "notebook-extension" / "tracker.jupyterlab-settings",
                {"windowingMode": "none"})
    ws.mkdir()
    port, token = _free_port(), "parms" + os.urandom(12).hex()
    env = dict(os.environ, JUPYTER_CONFIG_DIR=str(cfg), JUPYTER_RUNTIME_DIR=str(tmp_path / "runtime"),
               PARMSLAB_FAST="1", PARMSLAB_3D="static", PYTHONUNBUFFERED="1")
    env.pop("MPLBACKEND", None)           # the kernel's inline backend shows the notebook's figures
    cmd = [sys.executable, "-m", "jupyter", "lab", "--no-browser", "--ip=127.0.0.1", f"--port={port}",
           f"--IdentityProvider.token={token}", f"--ServerApp.root_dir={nbdir}",
           f"--LabApp.workspaces_dir={ws}", f"--LabApp.user_settings_dir={settings}",
           "--LabApp.expose_app_in_browser=True", "--ServerApp.port_retries=0",
           "--LabApp.news_url=", "--ServerApp.disable_check_xsrf=False"]
    if hasattr(os, "geteuid") and os.geteuid() == 0:
        cmd.append("--allow-root")
    log = open(tmp_path / "jupyter.log", "w")
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, cwd=nbdir)
    base = f"http://127.0.0.1:{port}"
    try:
        t0 = time.monotonic()
        while True:
            if proc.poll() is not None:
                raise RuntimeError("jupyter lab exited:\n" + (tmp_path / "jupyter.log").read_text()[-3000:])
            try:
                with urllib.request.urlopen(f"{base}/api/status?token={token}", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if time.monotonic() - t0 > 60:
                raise RuntimeError("jupyter lab did not answer within 60 s:\n"
                                   + (tmp_path / "jupyter.log").read_text()[-3000:])
            time.sleep(0.3)
        yield base, token, nbdir
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
        log.close()


# JavaScript helpers run in the page (the lab is exposed as window.jupyterapp)
JS_KERNEL_READY = """() => {
  const w = window.jupyterapp && window.jupyterapp.shell.currentWidget;
  const k = w && w.sessionContext && w.sessionContext.session && w.sessionContext.session.kernel;
  return !!(k && k.status === 'idle' && w.content && w.content.widgets.length > 0);
}"""

JS_RUN_ALL = """() => window.jupyterapp.commands.execute('notebook:run-all-cells')"""

JS_ALL_DONE = """() => {
  const w = window.jupyterapp.shell.currentWidget;
  const k = w.sessionContext.session.kernel;
  const cells = w.content.widgets.filter(c => c.model.type === 'code');
  const busy = Array.from(document.querySelectorAll('.jp-InputPrompt')).some(p => p.textContent.includes('*'));
  const failed = cells.some(c => Array.from({length: c.model.outputs.length},
                                          (_, i) => c.model.outputs.get(i).type).includes('error'));
  return k.status === 'idle' && !busy && (failed || cells.every(c => c.model.executionCount !== null));
}"""

JS_ERRORS = """() => {
  const w = window.jupyterapp.shell.currentWidget;
  const out = [];
  for (const c of w.content.widgets) {
    if (c.model.type !== 'code') continue;
    for (let i = 0; i < c.model.outputs.length; i++) {
      const o = c.model.outputs.get(i);
      if (o.type === 'error') out.push(o.toJSON().ename + ': ' + o.toJSON().evalue);
    }
  }
  return out;
}"""

JS_EXEC = """async (code) => {
  const k = window.jupyterapp.shell.currentWidget.sessionContext.session.kernel;
  const fut = k.requestExecute({code: code, silent: false, store_history: false});
  let text = '';
  let err = null;
  fut.onIOPub = (msg) => {
    const t = msg.header.msg_type;
    if (t === 'stream') text += msg.content.text;
    if (t === 'error') err = msg.content.ename + ': ' + msg.content.evalue;
  };
  await fut.done;
  return {text: text, error: err};
}"""


def _kernel(page, code: str) -> dict:
    res = page.evaluate(JS_EXEC, code)
    assert res["error"] is None, f"kernel error running {code!r}: {res['error']}"
    return json.loads(res["text"].strip().splitlines()[-1])


@pytest.mark.timeout(600)
def test_notebook_08_in_chromium(lab_server):
    assert CHROMIUM.exists(), f"Debian's chromium is needed at {CHROMIUM} (apt-get install chromium)"
    from playwright.sync_api import sync_playwright

    base, token, nbdir = lab_server
    OUT.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True,
                                     timeout=60_000)
        try:
            page = browser.new_page(viewport={"width": 1500, "height": 1100})
            page.set_default_timeout(60_000)
            console: list[str] = []
            page.on("console", lambda m: console.append(m.text) if m.type == "error" else None)
            # JupyterLab loads ~10 MB of scripts: on a busy 2-core machine "load" can take > 60 s
            page.goto(f"{base}/lab/tree/{NOTEBOOK}?token={token}", timeout=180_000, wait_until="domcontentloaded")
            page.wait_for_selector(".jp-Notebook", timeout=180_000)
            page.wait_for_function(JS_KERNEL_READY, timeout=90_000, polling=500)
            page.evaluate(JS_RUN_ALL)
            try:
                page.wait_for_function(JS_ALL_DONE, timeout=120_000, polling=500)
            finally:
                page.screenshot(path=str(OUT / "01_run_all.png"), full_page=True)
            errors = page.evaluate(JS_ERRORS)
            assert errors == [], f"notebook cells raised: {errors}"
            # every widget of the lab rendered (a widget whose view fails shows a JS error box instead)
            bad = [m for m in console if "Could not create a view" in m or "Error setting state" in m]
            assert bad == [], f"widget views failed in the browser: {bad[:5]}"
            for css in ("parms-lab", "parms-pred-map", "parms-surface3d", "parms-canvas", "parms-target-map"):
                # views render asynchronously after the kernel reports the cells done: wait for them
                try:
                    page.wait_for_selector(f".{css}", state="attached", timeout=60_000)
                except Exception:  # noqa: BLE001 - playwright's TimeoutError
                    page.screenshot(path=str(OUT / f"missing_{css}.png"), full_page=True)
                assert page.locator(f".{css}").count() >= 1, f"no rendered .{css} in the page"

            # ---------------------------------------------------- 1. drag a slider
            before = _kernel(page, "import json; print(json.dumps({'v': float(lab.voltage.V[0, 0]), "
                                   "'rev': lab.voltage.revision, 'digest': lab.voltage.surface_digest()}))")
            handle = page.locator(".parms-v-0-0 .noUi-handle").first
            handle.scroll_into_view_if_needed()
            track = page.locator(".parms-v-0-0 .noUi-target").first.bounding_box()
            box = handle.bounding_box()
            assert box is not None and track is not None, "slider (0, 0) is not rendered"
            x0, y0 = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
            x1 = track["x"] + 0.8 * track["width"]      # towards +0.6 V on a [-1, 1] slider
            page.mouse.move(x0, y0)
            page.mouse.down()
            for k in range(1, 11):                       # a real drag: several move events
                page.mouse.move(x0 + (x1 - x0) * k / 10, y0)
                page.wait_for_timeout(30)
            page.mouse.up()
            page.wait_for_function(
                "() => /V\\[0,0\\]=/.test(document.querySelector('.parms-readout').textContent)", timeout=30_000)
            page.wait_for_timeout(500)
            page.screenshot(path=str(OUT / "02_slider_dragged.png"))
            after = _kernel(page, "import json; print(json.dumps({'v': float(lab.voltage.V[0, 0]), "
                                  "'rev': lab.voltage.revision, 'digest': lab.voltage.surface_digest(), "
                                  "'slider': float(lab.voltage.sliders[0][0].value)}))")
            assert after["v"] > before["v"] + 0.2, f"kernel did not see the drag: {before} -> {after}"
            assert abs(after["v"] - after["slider"]) < 1e-12
            assert after["rev"] > before["rev"] and after["digest"] != before["digest"], \
                f"surface data did not change: {before} -> {after}"
            # the 3-D view was redrawn by the drag (on the kernel's widget thread) and is an intact image
            img = _kernel(page, "import io, json, numpy as np\nfrom PIL import Image\nlab.voltage.view3d.flush()\n"
                                "a = np.asarray(Image.open(io.BytesIO(lab.voltage.view3d.png)).convert('RGB')).astype(int)\n"
                                "print(json.dumps({'shape': a.shape, 'white': float(np.mean(np.all(a > 245, axis=-1))), "
                                "'error': lab.voltage.view3d.error}))")
            assert img["shape"] == [320, 420, 3] and 0.3 < img["white"] < 0.98 and not img["error"], img
            readout = page.locator(".parms-readout").inner_text()
            assert after["digest"] in readout, f"readout {readout!r} does not show the new surface"

            # ---------------------------------------------------- 2. paint a target
            _kernel(page, "lab.sketch.clear(); import json; print(json.dumps(lab.sketch.paints))")
            p0 = _kernel(page, "import json; print(json.dumps(lab.sketch.paints))")
            for r, c in [(5, 5), (5, 6), (6, 5)]:
                cell = page.locator(f".parms-cell-{r}-{c}").first
                cell.scroll_into_view_if_needed()
                cell.click()
                page.wait_for_function(
                    f"() => document.querySelector('.parms-sketch-status').textContent.includes('painted cell {r},{c}')",
                    timeout=30_000)
            painted = _kernel(page, "import json; print(json.dumps({'paints': lab.sketch.paints, "
                                    "'max': float(lab.sketch.target.max())}))")
            assert painted["paints"] == p0 + 3 and painted["max"] > 1.0, painted
            page.screenshot(path=str(OUT / "03_target_painted.png"))

            # ---------------------------------------------------- 3. actuate
            dev0 = _kernel(page, "import json; d = lab.link.device; print(json.dumps({'frames': lab.link.frames, "
                                 "'steps': (d.state.steps if d is not None else 0)}))")
            button = page.locator("button.parms-actuate").first
            button.scroll_into_view_if_needed()
            button.click()
            page.wait_for_function(
                "() => /frame done|failed/.test(document.querySelector('.parms-sketch-status').textContent)",
                timeout=90_000)
            page.wait_for_timeout(300)
            page.screenshot(path=str(OUT / "04_actuated.png"))
            status = page.locator(".parms-sketch-status").inner_text()
            assert "frame done" in status, status
            dev1 = _kernel(page, (
                "import json\n"
                "from parmslab.device.protocol import schedule_wire_steps\n"
                "from parmslab.scan import progressive\n"
                "d = lab.link.device; V = lab.sketch.outcome.V\n"
                "wires = [w.relays for w in schedule_wire_steps(progressive(V, dwell=lab.link.dwell))]\n"
                "got = [r for _, r in d.history][-len(wires) - 1:]\n"
                "print(json.dumps({'frames': lab.link.frames, 'steps': d.state.steps, "
                "'ok': lab.sketch.last_frame.ok, 'relays_match': got == wires + [0], 'n': len(wires), "
                "'painted_target': bool(abs(lab.sketch.outcome.target - lab.sketch.target).max() == 0), "
                "'measured': lab.sketch.last_frame.measured is not None}))"))
            assert dev1["frames"] == dev0["frames"] + 1, (dev0, dev1)
            assert dev1["steps"] == dev0["steps"] + dev1["n"] == dev0["steps"] + 12, (dev0, dev1)
            # the device switched its relays exactly as the PS frame of the painted target's voltages
            assert dev1["relays_match"] and dev1["painted_target"], dev1
            assert dev1["ok"] and dev1["measured"], dev1
        finally:
            browser.close()
