"""The inspect gallery in a real headless browser: every image of the gallery and of every scene page loads, and every
link resolves. Needs Chromium (``scripts/test.sh`` installs the distribution's package when it can); skips with the
reason where there is none."""

from __future__ import annotations

import functools
import json
import re
import shutil
import subprocess
import threading
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer

import pytest

from pipeline.mining import MineConfig
from pipeline.stages.inspect import InspectConfig, run_inspect
from pipeline.stages.mine import run_mine
from tests.test_mine import make_bank, make_log, shard_dir, shifted

_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
          "--disable-background-networking", "--disable-component-update", "--disable-sync",
          "--disable-dev-shm-usage", "--virtual-time-budget=20000")

# Loads each page in an iframe (same origin), waits for its images, HEAD-fetches each link, writes JSON to the DOM.
_CHECKER = """<!doctype html><html><head><meta charset='utf-8'></head><body><pre id='out'>PENDING</pre><script>
const pages = %s;
async function check(url) {
  const fr = document.createElement('iframe');
  fr.style.width = '1400px'; fr.style.height = '900px';
  document.body.appendChild(fr);
  await new Promise(r => { fr.onload = r; fr.src = url; });
  const doc = fr.contentDocument;
  const imgs = Array.from(doc.images);
  await Promise.all(imgs.map(im => im.complete ? null : new Promise(r => { im.onload = im.onerror = r; })));
  const badImages = imgs.filter(im => !(im.complete && im.naturalWidth > 0)).map(im => im.getAttribute('src'));
  const links = Array.from(doc.querySelectorAll('a[href]')).map(a => a.href);
  const badLinks = [];
  for (const h of links) {
    try { const r = await fetch(h, {method: 'HEAD'}); if (!r.ok) badLinks.push(h + ' ' + r.status); }
    catch (e) { badLinks.push(h + ' ' + e); }
  }
  fr.remove();
  return {url: url, images: imgs.length, badImages: badImages, links: links.length, badLinks: badLinks};
}
(async () => {
  const out = [];
  try { for (const p of pages) out.push(await check(p)); }
  catch (e) { out.push({error: String(e)}); }
  document.getElementById('out').textContent = '@@BE' + 'GIN@@' + JSON.stringify(out) + '@@E' + 'ND@@';
})();
</script></body></html>
"""


def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        path = shutil.which(name)
        if path:
            return path
    pytest.skip("no Chromium on this machine (scripts/test.sh installs the distribution's 'chromium' package when "
                "apt-get and root are available)")


class _Quiet(SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:  # keep pytest output clean
        pass


@pytest.fixture(scope="module")
def gallery(tmp_path_factory):
    root = tmp_path_factory.mktemp("browser")
    shards, _ = shard_dir(root / "shards", [make_log("parked")])
    bank = make_bank(root / "bank", [shifted(0.3), shifted(-0.8), shifted(-1.5), shifted(-0.6)])
    run_mine(shards, bank, root / "neg", MineConfig(perturb=False))
    run_inspect(root / "neg", root / "gallery", InspectConfig(size_px=400, max_scenes=3))
    return root / "gallery"


def test_gallery_and_scene_pages_load_in_a_browser(gallery, tmp_path):
    browser = _chromium()
    pages = ["index.html"] + sorted(f"scenes/{p.name}" for p in (gallery / "scenes").glob("*.html"))
    assert len(pages) == 4
    # a control page with a missing image and a dead link: the checker must report both
    (gallery / "_broken.html").write_text("<!doctype html><img src='thumbs/missing.jpg'><a href='nowhere.html'>x</a>")
    (gallery / "_check.html").write_text(_CHECKER % json.dumps(pages + ["_broken.html"]))
    server = ThreadingHTTPServer(("127.0.0.1", 0),
                                 functools.partial(_Quiet, directory=str(gallery)))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}/_check.html"
        try:
            proc = subprocess.run([browser, *_FLAGS, f"--user-data-dir={tmp_path / 'profile'}", "--dump-dom", url],
                                  capture_output=True, text=True, timeout=120)
        except subprocess.TimeoutExpired:
            pytest.fail("chromium --dump-dom did not finish in 120 s")
    finally:
        server.shutdown()
        server.server_close()
    m = re.search(r"@@BEGIN@@(.*?)@@END@@", proc.stdout, re.S)  # (the markers are split in the page's source)
    if m is None and proc.returncode != 0:
        pytest.skip(f"Chromium is installed but cannot run here (exit {proc.returncode}): "
                    f"{proc.stderr.strip().splitlines()[-1:]}")
    assert m is not None, f"the checker page did not finish: {proc.stdout[-2000:]} {proc.stderr[-2000:]}"
    results = json.loads(m.group(1))
    assert [r.get("url") for r in results] == pages + ["_broken.html"], results
    control = results.pop()
    assert control["badImages"] == ["thumbs/missing.jpg"] and len(control["badLinks"]) == 1, control
    for r in results:
        assert not r["badImages"], r
        assert not r["badLinks"], r
    index = results[0]
    assert index["images"] == 3 + 3  # three charts, three thumbnails
    assert index["links"] >= 3 * 4  # thumbnail, scene, PNG, MCAP per card
    for r in results[1:]:
        assert r["images"] == 1 and r["links"] == 2  # the picture; MCAP and gallery links
