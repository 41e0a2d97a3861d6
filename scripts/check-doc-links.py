#!/usr/bin/env python3
"""Checks the relative links of the project's Markdown: every [text](path) and
![alt](path) that is not a URL must name a file or folder that exists, and a `#fragment`
must name a heading of the target (GitHub's anchors: lower case, punctuation dropped,
spaces as hyphens). Usage: scripts/check-doc-links.py [FILE.md ...] (default: README.md
and docs/**/*.md). Exits 1 and lists the broken links when there are any."""
import pathlib
import re
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
LINK = re.compile(r"!?\[(?:[^\]\[]|\[[^\]]*\])*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
FENCE = re.compile(r"^\s*(```|~~~)")


def anchor(heading: str) -> str:
    h = heading.strip().lower()
    h = re.sub(r"[^\w\- ]", "", h)  # GitHub drops punctuation but keeps _ and -
    return h.replace(" ", "-")


def headings(path: pathlib.Path) -> set:
    seen, out, fenced = {}, set(), False
    for line in path.read_text(encoding="utf-8").splitlines():
        if FENCE.match(line):
            fenced = not fenced
            continue
        m = None if fenced else re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m:
            a = anchor(m.group(1))
            n = seen.get(a, 0)
            seen[a] = n + 1
            out.add(a if n == 0 else f"{a}-{n}")
    return out


def links(path: pathlib.Path):
    fenced = False
    for no, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if FENCE.match(line):
            fenced = not fenced
            continue
        if fenced:
            continue
        # Links inside inline code are not links.
        for m in LINK.finditer(re.sub(r"`[^`]*`", "", line)):
            yield no, m.group(1)


def check(path: pathlib.Path) -> list:
    bad = []
    for no, target in links(path):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:, …
            continue
        file, _, frag = target.partition("#")
        dest = path if not file else (path.parent / file).resolve()
        if not dest.exists():
            bad.append(f"{path.relative_to(ROOT)}:{no}: {target}: no such file")
        elif frag and dest.suffix == ".md" and frag not in headings(dest):
            bad.append(f"{path.relative_to(ROOT)}:{no}: {target}: no heading #{frag} in {dest.relative_to(ROOT)}")
    return bad


def main() -> int:
    files = [pathlib.Path(a).resolve() for a in sys.argv[1:]] or [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    bad = [b for f in files for b in check(f)]
    for b in bad:
        print(b)
    print(f"{len(files)} files, {len(bad)} broken links", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
