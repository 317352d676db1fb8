"""Scene text is text: a scene whose title and description hold HTML payloads, opened in Chromium.

None of them runs (the ``window`` flags they would set stay unset) and no element they would inject
appears; the student reads them as the characters the teacher typed.
"""

from __future__ import annotations

import pytest

from hybridviz.scene import SCENES_DIR
from hybridviz.tools import browser as tooling

pytestmark = pytest.mark.browser

PAYLOADS = [
    '<iframe id="hv-injected-iframe" srcdoc="<script>parent.window.__hvIframe = 1</script>"></iframe>',
    '<img id="hv-injected-img" src="/none.png" onerror="window.__hvImg = 1">',
    '<script>window.__hvScript = 1</script>',
    '<style id="hv-injected-style">body { display: none !important }</style>',
    '<form id="hv-injected-form" action="/steal"><input name="password"><button>Log in</button></form>',
    '<div id="hv-injected-overlay" style="position: fixed; inset: 0; z-index: 99999; background: red">Session '
    'expired</div>',
    '<a id="hv-injected-link" href="data:text/html,<script>alert(1)</script>">data link</a>',
    '[markdown data link](data:text/html;base64,PHNjcmlwdD5hbGVydCgxKTwvc2NyaXB0Pg==)',
    '<svg id="hv-injected-svg" onload="window.__hvSvg = 1"></svg>',
]
FLAGS = ("__hvIframe", "__hvImg", "__hvScript", "__hvSvg", "__hvTitle")


@pytest.fixture()
def hostile_app(tmp_path):
    from hybridviz.ui.server import App

    text = (SCENES_DIR / "jig_hand.toml").read_text()
    start, end = text.index('description = """'), text.index('"""', text.index('description = """') + 17) + 3
    description = "description = '''\n" + "\n\n".join(PAYLOADS) + "\n'''"
    text = text[:start] + description + text[end:]
    text = text.replace('title = "Jig hand on a surface"',
                        "title = '<img src=\"/x.png\" onerror=\"window.__hvTitle = 1\">Hostile <b id=\"hv-injected-b\">jig</b>'")
    path = tmp_path / "hostile.toml"
    path.write_text(text, encoding="utf-8")
    app = App(host="127.0.0.1", port=0, scene=str(path))
    yield app
    app.stop()


def test_scene_text_with_html_payloads_is_shown_as_text(hostile_app, browser):
    context = browser.new_context(viewport={"width": 1400, "height": 900})
    try:
        page, session = tooling.connect(hostile_app, context)
        assert session.scene.id == "hostile"
        page.get_by_text("Session expired", exact=False).first.wait_for(timeout=10_000)  # the text is there
        page.wait_for_timeout(1500)  # time for an onerror, an onload or an iframe to run
        flags = page.evaluate(f"() => {list(FLAGS)}.filter(name => window[name] !== undefined)")
        assert flags == [], f"payloads ran: {flags}"
        injected = page.evaluate("""() => [
            ...document.querySelectorAll('[id^="hv-injected"]'),
            ...document.querySelectorAll('iframe[srcdoc], a[href^="data:"], a[href^="javascript:"]'),
        ].map(e => e.outerHTML.slice(0, 80))""")
        assert injected == [], f"elements injected: {injected}"
        body = page.evaluate("() => document.body.innerText")
        assert '<iframe id="hv-injected-iframe"' in body and "<style" in body and "<form" in body
        assert "Hostile <b" in body and "[markdown data link](data:" in body  # as typed
        assert page.evaluate("() => getComputedStyle(document.body).display") != "none"
    finally:
        context.close()
