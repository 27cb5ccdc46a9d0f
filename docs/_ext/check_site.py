"""Check the built site as a reader would meet it: every internal link and image resolves.

``python docs/_ext/check_site.py [docs/_build/html]`` reads every HTML page of the built site and
checks each ``href`` and ``src`` that is not external (http, https, mailto, data): the file it
names exists inside the site, and a ``#fragment`` names an ``id`` on that page. Prints one line per
broken reference and exits 1 if there is any, 0 otherwise.
"""

from __future__ import annotations

import sys
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlsplit

EXTERNAL = ("http", "https", "mailto", "data", "javascript", "tel", "ftp")


class _Page(HTMLParser):
    def __init__(self):
        super().__init__()
        self.ids: set[str] = set()
        self.refs: list[tuple[str, str]] = []  # (attribute, value)

    def handle_starttag(self, tag, attrs):
        for key, value in attrs:
            if key in ("id", "name") and value:
                self.ids.add(value)
            if value is None:
                continue
            if key == "href" and tag in ("a", "link"):
                self.refs.append(("href", value))
            elif key == "src" and tag in ("img", "script", "source", "iframe"):
                self.refs.append(("src", value))


def parse(path: Path) -> _Page:
    page = _Page()
    page.feed(path.read_text(encoding="utf-8", errors="replace"))
    return page


def broken_references(site: Path) -> list[str]:
    """``"page: attribute=value (why)"`` for every internal reference of ``site`` that does not resolve."""
    site = site.resolve()
    pages = {p: parse(p) for p in site.rglob("*.html")}
    broken = []
    for path, page in pages.items():
        for attribute, value in page.refs:
            parts = urlsplit(value)
            if parts.scheme in EXTERNAL or parts.netloc or value.startswith("//"):
                continue
            target = path if not parts.path else (path.parent / unquote(parts.path)).resolve()
            where = f"{path.relative_to(site)}: {attribute}={value}"
            if site not in target.parents and target != site:
                broken.append(f"{where} (outside the site)")
                continue
            if target.is_dir():
                target = target / "index.html"
            if not target.is_file():
                broken.append(f"{where} (no such file)")
                continue
            if parts.fragment and target.suffix == ".html":
                ids = pages[target].ids if target in pages else parse(target).ids
                if unquote(parts.fragment) not in ids:
                    broken.append(f"{where} (no id {parts.fragment!r} there)")
    return broken


def main(argv: list[str]) -> int:
    site = Path(argv[0] if argv else "docs/_build/html")
    if not (site / "index.html").is_file():
        print(f"check_site: {site}/index.html not found: build the site first (bash .ci/docs)", file=sys.stderr)
        return 2
    broken = broken_references(site)
    pages = sum(1 for _ in site.rglob("*.html"))
    for line in broken:
        print(line)
    print(f"check_site: {pages} pages, {len(broken)} broken internal link(s) or image(s)")
    return 1 if broken else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
