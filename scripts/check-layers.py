#!/usr/bin/env python3
"""The layering rule of src/, checked (`make lint`).

Reads the layer table from the fenced ```layers block of docs/ARCHITECTURE.md, finds every
reference from one top-level module of src/ to another, and fails on

  (a) a cycle among the top-level modules (printed with the file:line references of each
      edge), and
  (b) an edge the table forbids: a module may use the modules of its own layer and of the
      layers below it, never those above.

Edges listed as `pending:` in the table are accepted with a warning (with their references),
and so are the cycles that only they close; a `pending:` edge that no longer exists is a
failure, so the list is emptied as the code is.

What counts as a reference: `crate::X…` anywhere in code (`use` trees with groups
included, paths in expressions and types, `$crate` in macros), `super::…` that climbs to
the crate root and into another top-level module, and `gaze::X…` in src/main.rs (the
binary, shown as the module `main`). Comments and string and character literals are
skipped. `#[cfg(test)]` code counts too: unit tests are compiled into the library from
the same module tree, and a test that reaches upward (a low module's test building the
service) ties the low module's build to the high one just as other code does; the rule
is meant to be true of everything under src/. `--no-tests` shows the graph without them.

    scripts/check-layers.py              check (exit 1 on a failure)
    scripts/check-layers.py --graph      print the module graph with the edges' references
    scripts/check-layers.py --self-test  copy src/ to a temporary folder, add a back edge,
                                         and check that the checker fails naming the cycle

Python 3 standard library only.
"""

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

IDENT = r"[A-Za-z_][A-Za-z0-9_]*"


# ---------------------------------------------------------------------------------------
# Reading Rust: comments and literals blanked out (line numbers kept)


def strip_code(text):
    """Blanks comments, string, byte-string, raw-string and character literals with spaces
    (newlines kept), so what is left is code with the original line numbers."""
    out = []
    i, n = 0, len(text)

    def blank(s):
        return "".join("\n" if c == "\n" else " " for c in s)

    while i < n:
        c = text[i]
        if text.startswith("//", i):
            j = text.find("\n", i)
            j = n if j < 0 else j
            out.append(blank(text[i:j]))
            i = j
        elif text.startswith("/*", i):
            depth, j = 1, i + 2
            while j < n and depth:
                if text.startswith("/*", j):
                    depth, j = depth + 1, j + 2
                elif text.startswith("*/", j):
                    depth, j = depth - 1, j + 2
                else:
                    j += 1
            out.append(blank(text[i:j]))
            i = j
        elif c in "rb" and (i == 0 or not (text[i - 1].isalnum() or text[i - 1] == "_")):
            m = re.match(r'(br|rb|r|b)(#*)"', text[i:])
            if m and "r" in m.group(1):
                end = '"' + m.group(2)
                j = text.find(end, i + m.end())
                j = n if j < 0 else j + len(end)
                out.append(blank(text[i:j]))
                i = j
            elif m:  # b"…"
                j = skip_string(text, i + m.end())
                out.append(blank(text[i:j]))
                i = j
            elif text.startswith("b'", i):
                j = skip_char(text, i + 1)
                out.append(blank(text[i:j]))
                i = j
            else:
                out.append(c)
                i += 1
        elif c == '"':
            j = skip_string(text, i + 1)
            out.append(blank(text[i:j]))
            i = j
        elif c == "'":
            j = skip_char(text, i)
            if j is None:  # a lifetime or a label
                out.append(c)
                i += 1
            else:
                out.append(blank(text[i:j]))
                i = j
        else:
            out.append(c)
            i += 1
    return "".join(out)


def skip_string(text, j):
    """The index after the closing quote of a string whose body starts at j."""
    n = len(text)
    while j < n:
        if text[j] == "\\":
            j += 2
        elif text[j] == '"':
            return j + 1
        else:
            j += 1
    return n


def skip_char(text, i):
    """The index after a character literal starting at text[i] == "'", or None when it is
    a lifetime or a label."""
    m = re.match(r"'(\\(x[0-9a-fA-F]{2}|u\{[0-9a-fA-F_]+\}|.)|[^\\'\n])'", text[i:])
    return i + m.end() if m else None


def drop_cfg_test(code):
    """Blanks the items under `#[cfg(test)]` (the attribute up to the end of its item)."""
    out = list(code)
    for m in re.finditer(r"#\s*\[\s*cfg\s*\(\s*test\s*\)\s*\]", code):
        j, n = m.end(), len(code)
        depth = 0
        while j < n:
            ch = code[j]
            if ch in "([":
                depth += 1
            elif ch in ")]":
                depth -= 1
            elif ch == ";" and depth == 0:
                j += 1
                break
            elif ch == "{" and depth == 0:
                j = match_brace(code, j)
                break
            j += 1
        for k in range(m.start(), min(j, n)):
            if out[k] != "\n":
                out[k] = " "
    return "".join(out)


def match_brace(code, j):
    """The index after the brace that closes the one at code[j]."""
    depth = 0
    for k in range(j, len(code)):
        if code[k] == "{":
            depth += 1
        elif code[k] == "}":
            depth -= 1
            if depth == 0:
                return k + 1
    return len(code)


# ---------------------------------------------------------------------------------------
# The module tree and its references


def top_modules(src):
    mods = set()
    for name in os.listdir(src):
        p = os.path.join(src, name)
        if name.endswith(".rs") and name not in ("lib.rs", "main.rs"):
            mods.add(name[:-3])
        elif os.path.isdir(p) and os.path.exists(os.path.join(p, "mod.rs")):
            mods.add(name)
    return mods


def module_path(src, path):
    """src/a/b.rs and src/a/b/mod.rs → ["a", "b"]; src/main.rs → ["main"]; lib.rs → []."""
    rel = os.path.relpath(path, src).replace(os.sep, "/")
    if rel == "lib.rs":
        return []
    if rel == "main.rs":
        return ["main"]
    parts = rel[:-3].split("/")
    if parts[-1] == "mod":
        parts = parts[:-1]
    return parts


def inline_modules(code):
    """(start, end, name) of every inline `mod name { … }` in the code."""
    spans = []
    for m in re.finditer(r"\bmod\s+(" + IDENT + r")\s*\{", code):
        spans.append((m.end() - 1, match_brace(code, m.end() - 1), m.group(1)))
    return spans


def path_at(base, spans, pos):
    return base + [name for (s, e, name) in spans if s <= pos < e]


def group_heads(code, j):
    """The first identifiers of the items of a use group whose `{` is at code[j], with
    their positions (`crate::{a::x, b, c::{…}}` → a, b, c)."""
    heads = []
    end = match_brace(code, j)
    depth, k, start = 0, j + 1, j + 1
    while k < end - 1:
        ch = code[k]
        if ch == "{":
            depth += 1
        elif ch == "}":
            depth -= 1
        elif ch == "," and depth == 0:
            heads.append(start)
            start = k + 1
        k += 1
    heads.append(start)
    res = []
    for s in heads:
        m = re.match(r"\s*(" + IDENT + r")", code[s:end])
        if m:
            res.append((m.group(1), s + m.start(1)))
    return res


def references(src, with_tests=True):
    """{(from, to): [(file, line), …]} for every reference between top-level modules."""
    mods = top_modules(src)
    edges = {}
    files = []
    for dirpath, _dirs, names in os.walk(src):
        for name in names:
            if name.endswith(".rs"):
                files.append(os.path.join(dirpath, name))
    for path in sorted(files):
        with open(path, encoding="utf-8") as f:
            code = strip_code(f.read())
        if not with_tests:
            code = drop_cfg_test(code)
        base = module_path(src, path)
        if not base:
            continue  # lib.rs: the module declarations
        spans = inline_modules(code)
        rel = os.path.relpath(path, os.path.dirname(src)).replace(os.sep, "/")

        def add(target, pos):
            here = path_at(base, spans, pos)[0]
            if target in mods and target != here:
                line = code.count("\n", 0, pos) + 1
                edges.setdefault((here, target), []).append((rel, line))

        def after_root(pos):
            """What follows a path prefix that names the crate root, ending at pos."""
            m = re.match(r"\s*::\s*(\{|" + IDENT + r")", code[pos:])
            if not m:
                return
            if m.group(1) == "{":
                for name, p in group_heads(code, pos + m.start(1)):
                    add(name, p)
            else:
                add(m.group(1), pos + m.start(1))

        roots = [r"(?<![A-Za-z0-9_])\$?crate\b"]
        if base == ["main"]:
            roots.append(r"(?<![A-Za-z0-9_:])gaze\b")
        for pattern in roots:
            for m in re.finditer(pattern, code):
                after_root(m.end())
        # super::super::… chains: resolved against the module the chain is written in.
        for m in re.finditer(r"(?<![A-Za-z0-9_:])((?:super\s*::\s*)+)", code):
            ups = m.group(1).count("super")
            here = path_at(base, spans, m.start())
            if ups == len(here):
                after_root(m.end() - len(m.group(1)) + m.group(1).rstrip().rfind("super") + 5)
    return mods, edges


# ---------------------------------------------------------------------------------------
# The layer table


def read_table(doc):
    """The ```layers block: `layer NAME: mod mod …` lines bottom to top, and
    `pending: FROM -> TO  # reason` lines."""
    with open(doc, encoding="utf-8") as f:
        text = f.read()
    m = re.search(r"^```layers\n(.*?)^```", text, re.M | re.S)
    if not m:
        raise SystemExit(f"check-layers: no ```layers block in {doc}")
    first_line = text.count("\n", 0, m.start(1)) + 1
    layers, pending, errors = [], {}, []
    for k, raw in enumerate(m.group(1).splitlines()):
        where = f"{os.path.relpath(doc, ROOT)}:{first_line + k}"
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        pm = re.match(r"pending:\s*(" + IDENT + r")\s*->\s*(" + IDENT + r")\s*#\s*(\S.*)$", line)
        lm = re.match(r"layer\s+([\w-]+)\s*:\s*(.*?)\s*(#.*)?$", line)
        if pm:
            pending[(pm.group(1), pm.group(2))] = (pm.group(3).strip(), where)
        elif line.startswith("pending:"):
            errors.append(f"{where}: a pending edge is `pending: FROM -> TO  # reason`: {line}")
        elif lm:
            layers.append((lm.group(1), lm.group(2).split(), where))
        else:
            errors.append(f"{where}: not a `layer NAME: modules` or `pending:` line: {line}")
    return layers, pending, errors


# ---------------------------------------------------------------------------------------
# Graphs


def sccs(nodes, edges):
    """Tarjan's strongly connected components of the graph (nodes, {(a, b)})."""
    succ = {v: sorted(b for (a, b) in edges if a == v) for v in nodes}
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in succ[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            out.append(sorted(comp))

    for v in sorted(nodes):
        if v not in index:
            visit(v)
    return [c for c in out if len(c) > 1]


def a_cycle(comp, edges):
    """One shortest cycle through the first module of a strongly connected component."""
    inside = set(comp)
    start = comp[0]
    prev, frontier = {start: None}, [start]
    while frontier:
        nxt = []
        for v in frontier:
            for (a, b) in sorted(edges):
                if a != v or b not in inside:
                    continue
                if b == start:
                    path = [v]
                    while prev[path[-1]] is not None:
                        path.append(prev[path[-1]])
                    return list(reversed(path)) + [start]
                if b not in prev:
                    prev[b] = v
                    nxt.append(b)
        frontier = nxt
    return comp + [comp[0]]


def show_refs(refs, limit=None, indent="      "):
    lines = []
    shown = refs if limit is None else refs[:limit]
    for f, line in shown:
        lines.append(f"{indent}{f}:{line}")
    if limit is not None and len(refs) > limit:
        lines.append(f"{indent}… and {len(refs) - limit} more (--graph lists all)")
    return lines


# ---------------------------------------------------------------------------------------


def check(src, doc, out, with_tests=True, graph=False):
    """Prints the result to out; returns the number of failures."""
    mods, refs = references(src, with_tests)
    if os.path.exists(os.path.join(src, "main.rs")):
        mods = mods | {"main"}
    layers, pending, errors = read_table(doc)
    failures = list(errors)
    warnings = []

    layer_of = {}
    for i, (name, members, where) in enumerate(layers):
        for mod in members:
            if mod in layer_of:
                failures.append(f"{where}: `{mod}` is in two layers")
            layer_of[mod] = (i, name)
    for mod in sorted(mods - set(layer_of)):
        failures.append(f"src/{mod}: a top-level module in no layer of the table: add it to the ```layers block of docs/ARCHITECTURE.md")
    for mod in sorted(set(layer_of) - mods):
        failures.append(f"the layer table names `{mod}`, which is no top-level module of src/")

    if graph:
        print("The module graph (from → to: references):", file=out)
        for (a, b) in sorted(refs):
            la = layer_of.get(a, (None, "?"))[1]
            lb = layer_of.get(b, (None, "?"))[1]
            mark = "  [pending]" if (a, b) in pending else ""
            print(f"  {a} ({la}) → {b} ({lb}): {len(refs[(a, b)])}{mark}", file=out)
            for line in show_refs(refs[(a, b)]):
                print(line, file=out)
        print(file=out)

    # (b) the table's rule
    for (a, b), where_refs in sorted(refs.items()):
        if a not in layer_of or b not in layer_of:
            continue
        (ia, na), (ib, nb) = layer_of[a], layer_of[b]
        if ib > ia:
            if (a, b) in pending:
                reason, _ = pending[(a, b)]
                warnings.append(
                    [f"pending edge {a} ({na}) → {b} ({nb}), up the layers: {reason}"]
                    + show_refs(where_refs)
                )
            else:
                failures.append(
                    "\n".join(
                        [f"{a} ({na}) uses {b} ({nb}), a layer above it:"]
                        + show_refs(where_refs, 10)
                    )
                )
    for (a, b), (reason, where) in sorted(pending.items()):
        if (a, b) not in refs:
            failures.append(f"{where}: the pending edge {a} → {b} no longer exists: remove it from the table")
        elif a in layer_of and b in layer_of and layer_of[b][0] <= layer_of[a][0]:
            failures.append(f"{where}: the pending edge {a} → {b} is allowed by the layers anyway: remove it from the table")

    # (a) cycles: without the pending edges none may be left; those the pending edges close
    # are warnings.
    settled = {e for e in refs if e not in pending}
    for comp in sccs(mods, settled):
        cyc = a_cycle(comp, settled)
        lines = [f"a cycle among top-level modules: {' → '.join(cyc)}"
                 + (f" (all of {', '.join(comp)} are in one cycle)" if len(comp) > len(cyc) - 1 else "")]
        for a, b in zip(cyc, cyc[1:]):
            lines.append(f"    {a} → {b}:")
            lines.extend(show_refs(refs[(a, b)], 5))
        failures.append("\n".join(lines))
    if not any("a cycle" in f for f in failures):
        for comp in sccs(mods, set(refs)):
            cyc = a_cycle(comp, set(refs))
            warnings.append([f"a cycle closed only by pending edges: {' → '.join(cyc)}"
                             + (f" (all of {', '.join(comp)} are in one cycle)" if len(comp) > len(cyc) - 1 else "")])

    for w in warnings:
        print("warning: " + w[0], file=out)
        for line in w[1:]:
            print(line, file=out)
    for f in failures:
        print("error: " + f, file=out)
    n_edges = len(refs)
    if failures:
        print(f"check-layers: FAILED ({len(failures)} error(s), {len(warnings)} warning(s); "
              f"{len(mods)} modules, {n_edges} edges)", file=out)
    else:
        print(f"check-layers: ok ({len(mods)} modules in {len(layers)} layers, {n_edges} edges, "
              f"no cycle; {len(pending)} pending edge(s) still to remove)", file=out)
    return len(failures)


def self_test():
    """A deliberate back edge must fail with the cycle named; the tree as it is must pass."""
    src = os.path.join(ROOT, "src")
    doc = os.path.join(ROOT, "docs", "ARCHITECTURE.md")
    ok = True
    with tempfile.TemporaryDirectory(prefix="check-layers-") as tmp:
        copy = os.path.join(tmp, "src")
        shutil.copytree(src, copy)
        # The lowest layer's first module now uses the top of the daemon (`api`), which uses
        # it back: a cycle, and an edge up the layers.
        layers, _, _ = read_table(doc)
        low = layers[0][1][0]
        target = "api"
        low_file = os.path.join(copy, low + ".rs")
        if not os.path.exists(low_file):
            low_file = os.path.join(copy, low, "mod.rs")
        with open(low_file, "a", encoding="utf-8") as f:
            f.write(f"\n#[allow(unused_imports)]\nuse crate::{target}::Deliberate;\n")
        # And a reference that must not count: in a comment and in a string.
        with open(low_file, "a", encoding="utf-8") as f:
            f.write('\n// use crate::service;\nconst _NOT_A_PATH: &str = "crate::service::Core";\n')
        print(f"self-test: added `use crate::{target}::Deliberate;` to src/{os.path.relpath(low_file, copy)}")
        import io
        buf = io.StringIO()
        n = check(copy, doc, buf)
        text = buf.getvalue()
        # The errors (the pending edges' warnings are the tree's own, printed by the check).
        errors = text[text.index("error:"):] if "error:" in text else text
        print("".join("  | " + line + "\n" for line in errors.splitlines()))
        back = f"{low} → {target}"
        if n == 0:
            print("self-test: FAILED: the checker passed a tree with a back edge")
            ok = False
        if not re.search(r"a cycle among top-level modules: .*" + re.escape(back), text):
            print(f"self-test: FAILED: no cycle through `{back}` named")
            ok = False
        if f"{low} (" not in text or f"uses {target}" not in text:
            print(f"self-test: FAILED: the edge {low} → {target} is not named as up the layers")
            ok = False
        rel_low = "src/" + os.path.relpath(low_file, copy).replace(os.sep, "/")
        if rel_low + ":" not in text:
            print(f"self-test: FAILED: the reference's file:line ({rel_low}) is not printed")
            ok = False
        if f"{low} → service" in text or f"{low} (" in text and "uses service" in text:
            print("self-test: FAILED: a path in a comment or a string counted")
            ok = False
    # The parser on small cases.
    cases = [
        ("use crate::{a::x, b, c::{d, e}};", {"a", "b", "c"}),
        ("fn f() { crate::a::g(); let s = \"crate::b\"; } // crate::c", {"a"}),
        ("/* crate::b /* nested */ crate::c */ use crate :: a;", {"a"}),
        ("fn f<'a>(x: &'a str) -> char { let _ = '\"'; crate::a::g() }", {"a"}),
        ("let r = r#\"crate::b\"#; let q = b\"crate::c\"; crate::a::h();", {"a"}),
        ("#[cfg(test)]\nmod tests { use crate::b; }\nuse crate::a;", {"a", "b"}),
    ]
    for code, want in cases:
        with tempfile.TemporaryDirectory(prefix="check-layers-") as tmp:
            for m in ["a", "b", "c", "x"]:
                with open(os.path.join(tmp, m + ".rs"), "w") as f:
                    f.write("")
            with open(os.path.join(tmp, "x.rs"), "w") as f:
                f.write(code)
            _, refs = references(tmp)
            got = {b for (a, b) in refs if a == "x"}
            if got != want:
                print(f"self-test: FAILED: {code!r}: references {sorted(got)}, expected {sorted(want)}")
                ok = False
    # super:: chains: src/x/y.rs `super::super::a` is the crate's a; `super::z` stays in x.
    with tempfile.TemporaryDirectory(prefix="check-layers-") as tmp:
        os.makedirs(os.path.join(tmp, "x"))
        for m in ["a", "z"]:
            open(os.path.join(tmp, m + ".rs"), "w").close()
        open(os.path.join(tmp, "x", "mod.rs"), "w").close()
        with open(os.path.join(tmp, "x", "y.rs"), "w") as f:
            f.write("use super::super::a;\nuse super::z;\nmod t { use super::super::super::z; }\n")
        _, refs = references(tmp)
        got = {k: [ln for _, ln in v] for k, v in refs.items()}
        if got != {("x", "a"): [1], ("x", "z"): [3]}:
            print(f"self-test: FAILED: super:: chains resolved to {got}")
            ok = False
    # Without the tests' code: only the `use` outside #[cfg(test)].
    with tempfile.TemporaryDirectory(prefix="check-layers-") as tmp:
        for m in ["a", "b"]:
            open(os.path.join(tmp, m + ".rs"), "w").close()
        with open(os.path.join(tmp, "x.rs"), "w") as f:
            f.write("use crate::a;\n#[cfg(test)]\nmod tests {\n    use crate::b;\n}\n")
        _, refs = references(tmp, with_tests=False)
        if set(refs) != {("x", "a")}:
            print(f"self-test: FAILED: --no-tests kept {sorted(refs)}")
            ok = False
    # The table's rules on a small tree: low uses high (up the layers) and high uses low.
    import io
    with tempfile.TemporaryDirectory(prefix="check-layers-") as tmp:
        src_t = os.path.join(tmp, "src")
        os.makedirs(src_t)
        with open(os.path.join(src_t, "low.rs"), "w") as f:
            f.write("use crate::high::X;\n")
        with open(os.path.join(src_t, "high.rs"), "w") as f:
            f.write("use crate::low::Y;\n")
        open(os.path.join(src_t, "mid.rs"), "w").close()

        def run(table):
            doc_t = os.path.join(tmp, "doc.md")
            with open(doc_t, "w") as f:
                f.write("```layers\nlayer a: low mid\nlayer b: high\n" + table + "```\n")
            buf = io.StringIO()
            return check(src_t, doc_t, buf), buf.getvalue()

        n, text = run("")
        if n == 0 or "low (a) uses high (b)" not in text or "src/low.rs:1" not in text:
            print("self-test: FAILED: an edge up the layers passed:\n" + text)
            ok = False
        n, text = run("pending: low -> high  # being removed\n")
        if n != 0 or "warning: pending edge low (a) → high (b)" not in text or "src/low.rs:1" not in text:
            print("self-test: FAILED: a pending edge is not a warning with its references:\n" + text)
            ok = False
        n, text = run("pending: low -> high  # being removed\npending: mid -> high  # gone\n")
        if n == 0 or "the pending edge mid → high no longer exists" not in text:
            print("self-test: FAILED: a pending edge that no longer exists passed:\n" + text)
            ok = False
        n, text = run("pending: high -> low  # allowed anyway\npending: low -> high  # being removed\n")
        if n == 0 or "is allowed by the layers anyway" not in text:
            print("self-test: FAILED: a pending edge the layers allow passed:\n" + text)
            ok = False
    # The tree as it is passes.
    buf = io.StringIO()
    if check(src, doc, buf):
        print("self-test: FAILED: the tree as it is does not pass:\n" + buf.getvalue())
        ok = False
    print("self-test: " + ("ok" if ok else "FAILED"))
    return 0 if ok else 1


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--graph", action="store_true", help="print the module graph with every reference")
    ap.add_argument("--no-tests", action="store_true", help="leave #[cfg(test)] code out")
    ap.add_argument("--self-test", action="store_true", help="check the checker on a deliberate back edge")
    ap.add_argument("--src", default=os.path.join(ROOT, "src"))
    ap.add_argument("--doc", default=os.path.join(ROOT, "docs", "ARCHITECTURE.md"))
    args = ap.parse_args()
    if args.self_test:
        return self_test()
    return 1 if check(args.src, args.doc, sys.stdout, not args.no_tests, args.graph) else 0


if __name__ == "__main__":
    sys.exit(main())
