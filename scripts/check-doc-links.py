#!/usr/bin/env python3
"""Checks the relative links of the project's Markdown: every [text](path) and
![alt](path) that is not a URL must name a file or folder that exists, and a `#fragment`
must name a heading of the target (GitHub's anchors: lower case, punctuation dropped,
spaces as hyphens). Also checks the table of curl examples at the end of
docs/guide/api.md: each `file:line` in its first column must be a line with a curl
command. Usage: scripts/check-doc-links.py [FILE.md ...] (default: README.md and
docs/**/*.md). Exits 1 and lists what is broken when anything is."""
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


def check_curl_table() -> list:
    """The first column of the curl table: `README.md:42, looking.md:17`, `learning.md:56, 82`,
    `learning.md:50–51`; guides are in docs/guide/, README.md at the root."""
    api = ROOT / "docs/guide/api.md"
    text = api.read_text(encoding="utf-8")
    if "## The curl examples and their tests" not in text:
        return [f"{api.relative_to(ROOT)}: no curl table"]
    bad, rows = [], 0
    for line in text.split("## The curl examples and their tests", 1)[1].splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if not line.startswith("|") or cells[0] in ("where", "") or set(cells[0]) <= set("-"):
            continue
        rows += 1
        file = None
        for item in cells[0].split(","):
            m = re.fullmatch(r"\s*(?:([\w.-]+\.md):)?(\d+)(?:[–-](\d+))?\s*", item)
            if not m or not (m.group(1) or file):
                bad.append(f"{api.relative_to(ROOT)}: cannot read {item!r} in {cells[0]!r}")
                continue
            file = m.group(1) or file
            path = ROOT / file if file == "README.md" else ROOT / "docs/guide" / file
            lines = path.read_text(encoding="utf-8").splitlines() if path.exists() else []
            a, b = int(m.group(2)), int(m.group(3) or m.group(2))
            if not any("curl" in l for l in lines[a - 1 : b]):
                bad.append(f"{api.relative_to(ROOT)}: {file} line {a}: not a curl example")
    # Every curl command of the README and the guides is in the table.
    listed = set()
    for line in text.split("## The curl examples and their tests", 1)[1].splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        file = None
        for item in cells[0].split(",") if line.startswith("|") else []:
            m = re.fullmatch(r"\s*(?:([\w.-]+\.md):)?(\d+)(?:[–-](\d+))?\s*", item)
            if m and (m.group(1) or file):
                file = m.group(1) or file
                listed.update((file, n) for n in range(int(m.group(2)), int(m.group(3) or m.group(2)) + 1))
    for path in [ROOT / "README.md", *sorted((ROOT / "docs/guide").glob("*.md"))]:
        for no, l in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if re.search(r"(^|`|; )curl -", l) and (path.name, no) not in listed:
                bad.append(f"{path.relative_to(ROOT)}:{no}: a curl example missing from the table in docs/guide/api.md")
    return bad if rows else bad + [f"{api.relative_to(ROOT)}: the curl table has no rows"]


def main() -> int:
    files = [pathlib.Path(a).resolve() for a in sys.argv[1:]] or [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    bad = [b for f in files for b in check(f)] + (check_curl_table() if len(sys.argv) == 1 else [])
    for b in bad:
        print(b)
    print(f"{len(files)} files, {len(bad)} broken", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
