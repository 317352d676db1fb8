"""Fixtures for the browser tests: one live app server and one headless Chromium for the whole run."""

from __future__ import annotations

import pytest

from hybridviz.tools import browser as tooling


@pytest.fixture(scope="session")
def live_app():
    """The app serving on a free port of 127.0.0.1, in this process (sessions are inspectable)."""
    from hybridviz.ui.server import App

    app = App(host="127.0.0.1", port=0, scene="jig_hand")
    yield app
    app.stop()


@pytest.fixture(scope="session")
def browser():
    """Debian's Chromium driven by Playwright, headless."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        chromium = tooling.launch(p)
        yield chromium
        chromium.close()


@pytest.fixture()
def open_tab(live_app, browser):
    """Open the app in a fresh browser context; return (page, session) once it has connected."""
    contexts = []

    def opener():
        context = browser.new_context(viewport={"width": 1400, "height": 900}, accept_downloads=True)
        contexts.append(context)
        return tooling.connect(live_app, context)

    yield opener
    for context in contexts:
        context.close()
