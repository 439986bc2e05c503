"""Shared by tests/test_web_runtime.py and benchmarks/bench_web.py: serve the repository over HTTP on
127.0.0.1 and run the demo page (sdk/web/demo/) in Debian's headless Chromium through playwright-core
(sdk/web/test/run_demo.mjs), which writes what the page computed and its screenshots.

Needs /usr/bin/chromium (or $CRANIO_CHROMIUM), node, and sdk/web/node_modules from ``npm ci``
(scripts/install_web_deps.sh installs both). Never a browser downloaded by playwright.
"""
from __future__ import annotations

import contextlib
import functools
import http.server
import json
import os
import shutil
import subprocess
import threading
from pathlib import Path
from typing import Any, Dict, Iterator, Optional, Sequence

REPO = Path(__file__).resolve().parents[1]
WEB = REPO / "sdk" / "web"
DRIVER = WEB / "test" / "run_demo.mjs"
NEEDED_PACKAGES = ("onnxruntime-web", "three", "playwright-core")
#: URL prefix the test server maps to an extra directory (tampered bundles made by the tests)
EXTRA_PREFIX = "/__extra__/"


def chromium() -> str:
    return os.environ.get("CRANIO_CHROMIUM", "/usr/bin/chromium")


def missing() -> Optional[str]:
    """Why the browser tests cannot run here, or None."""
    if not os.access(chromium(), os.X_OK):
        return f"{chromium()} not found (Debian's chromium; scripts/install_web_deps.sh installs it)"
    if shutil.which("node") is None:
        return "node not found (scripts/install_cpp_deps.sh installs npm and node)"
    absent = [p for p in NEEDED_PACKAGES if not (WEB / "node_modules" / p / "package.json").is_file()]
    if absent:
        return f"sdk/web/node_modules lacks {absent} (run scripts/install_web_deps.sh, i.e. npm ci in sdk/web)"
    return None


@contextlib.contextmanager
def serve(extra_dir: Optional[Path] = None) -> Iterator[str]:
    """The repository root (and ``extra_dir`` under EXTRA_PREFIX) on http://127.0.0.1:PORT/ in a thread.
    127.0.0.1 is a secure context, so the page has SubtleCrypto and service workers."""
    root = str(REPO)

    class Handler(http.server.SimpleHTTPRequestHandler):
        def __init__(self, *a: Any, **k: Any) -> None:
            super().__init__(*a, directory=root, **k)

        def translate_path(self, path: str) -> str:
            if extra_dir is not None and path.startswith(EXTRA_PREFIX):
                rel = path[len(EXTRA_PREFIX):].split("?", 1)[0].split("#", 1)[0]
                return str(Path(extra_dir, *[p for p in rel.split("/") if p not in ("", ".", "..")]))
            return super().translate_path(path)

        def log_message(self, *a: Any) -> None:  # quiet: the page's own errors are reported instead
            pass

    Handler.extensions_map = {**Handler.extensions_map, ".mjs": "text/javascript", ".wasm": "application/wasm"}
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    t = threading.Thread(target=httpd.serve_forever, daemon=True)
    t.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}/"
    finally:
        httpd.shutdown()
        httpd.server_close()


def run_demo(base_url: str, photos: Sequence[Path], out: Path, offline: bool = True,
             bad_bundles: Sequence[str] = (), bad_images: Sequence[Path] = (), repeat: int = 0,
             timeout: float = 240, query: str = "") -> Dict[str, Any]:
    """Run the demo page on ``photos`` (and the error cases); returns run_demo.mjs's results.json.
    ``query``: URL parameters for the page, e.g. "bundle=<url>&sw=0"."""
    out.mkdir(parents=True, exist_ok=True)
    cfg = {"url": base_url + "sdk/web/demo/" + (f"?{query}" if query else ""), "photos": [str(p) for p in photos], "out": str(out),
           "chromium": chromium(), "offline": offline, "bad_bundles": list(bad_bundles),
           "bad_images": [str(p) for p in bad_images], "repeat": repeat, "timeout_ms": int(timeout * 1000)}
    try:
        r = subprocess.run(["node", str(DRIVER), json.dumps(cfg)], cwd=WEB, capture_output=True, text=True,
                           timeout=timeout + 30)
    except subprocess.TimeoutExpired as e:
        raise RuntimeError(f"run_demo.mjs did not finish in {timeout + 30:.0f} s:\n{e.stdout}\n{e.stderr}") from None
    path = out / "results.json"
    if not path.is_file():
        raise RuntimeError(f"run_demo.mjs wrote no results (exit {r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
    res = json.loads(path.read_text())
    if "fatal" in res:
        raise RuntimeError(f"run_demo.mjs failed: {res['fatal']}\nconsole:\n" + "\n".join(res.get("console", [])[-30:]))
    return res


@functools.lru_cache(maxsize=None)
def python_predictor():
    import cranio
    return cranio.Predictor.from_bundle()
