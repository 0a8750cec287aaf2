"""/docs and /redoc work on an air-gapped network: every script, stylesheet, image and font they load is one of the
service's own URLs, and those URLs answer."""

from __future__ import annotations

import re
from pathlib import Path

from service_helpers import demo_maps_dir, fixture_app

_REF = re.compile(r"""(?:src|href)\s*=\s*["']([^"']+)["']""")


def _references(html: str) -> tuple[list[str], list[str]]:
    """(attribute and url() references, every absolute http(s) URL anywhere in the page)."""
    refs = _REF.findall(html)
    absolute = re.findall(r"https?://[^\s\"'<>)]+", html)
    return refs, absolute


def test_docs_pages_reference_only_the_services_own_urls(tmp_path: Path) -> None:
    client = fixture_app(tmp_path, demo_maps_dir(tmp_path / "maps"))
    try:
        for page in ("/docs", "/redoc"):
            r = client.get(page)
            assert r.status_code == 200 and "text/html" in r.headers["content-type"]
            refs, absolute = _references(r.text)
            assert not absolute, f"{page} loads from the network: {absolute}"
            assert refs, page
            for ref in refs:
                assert ref.startswith("/"), (page, ref)
                got = client.get(ref)
                assert got.status_code == 200 and len(got.content) > 1000, (page, ref, got.status_code)
            assert "fonts.googleapis" not in r.text
        assert "'/openapi.json'" in client.get("/docs").text or '"/openapi.json"' in client.get("/docs").text
        assert client.get("/openapi.json").status_code == 200
        assert client.get("/docs/oauth2-redirect").status_code == 200
    finally:
        client.close()
