"""The site checker of .ci/docs-check (docs/_ext/check_site.py) finds what a reader would trip on:
a link to a missing page, a missing image, an anchor that is not there; and passes a site whose
internal references all resolve. (The built site itself is checked by .ci/docs-check in .ci/run.)"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "docs" / "_ext"))

import check_site  # noqa: E402


def _site(tmp_path: Path, body: str) -> Path:
    (tmp_path / "api").mkdir()
    (tmp_path / "img.png").write_bytes(b"\x89PNG")
    (tmp_path / "api" / "rl.html").write_text('<h1 id="rl-fit-value">fit_value</h1><a href="../index.html">home</a>')
    (tmp_path / "index.html").write_text(f"<html><body>{body}</body></html>")
    return tmp_path


def test_a_site_whose_references_resolve_passes(tmp_path):
    site = _site(tmp_path, '<a href="api/rl.html#rl-fit-value">x</a><img src="img.png"><a href="#top" id="top">t</a>'
                           '<a href="https://example.org/missing">external, not fetched</a><a href="api/">folder</a>')
    (tmp_path / "api" / "index.html").write_text("<p>api</p>")
    assert check_site.broken_references(site) == []
    assert check_site.main([str(site)]) == 0


def test_broken_links_images_and_anchors_are_reported(tmp_path):
    site = _site(tmp_path, '<a href="api/nope.html">a</a><img src="images/missing.png">'
                           '<a href="api/rl.html#no-such-anchor">b</a><a href="../../etc/passwd">c</a>')
    broken = check_site.broken_references(site)
    assert len(broken) == 4, broken
    assert any("api/nope.html (no such file)" in b for b in broken)
    assert any("images/missing.png (no such file)" in b for b in broken)
    assert any("no id 'no-such-anchor'" in b for b in broken)
    assert any("outside the site" in b for b in broken)
    assert check_site.main([str(site)]) == 1


def test_an_unbuilt_site_is_a_usage_error(tmp_path):
    assert check_site.main([str(tmp_path)]) == 2
