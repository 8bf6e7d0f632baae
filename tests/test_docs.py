"""Every relative markdown link in README.md and docs/*.md points to a file that exists, and every
`#anchor` to a heading of its target (GitHub's slugs). Links in fenced code blocks are ignored."""

import re
from pathlib import Path
from urllib.parse import unquote

ROOT = Path(__file__).resolve().parents[1]

_FENCE = re.compile(r"^ {0,3}(`{3,}|~{3,})")
_HEADING = re.compile(r"^ {0,3}(#{1,6})[ \t]+(.*?)(?:[ \t]+#+)?[ \t]*$")
_CODE_SPAN = re.compile(r"(`+)(.+?)\1", re.S)
# [text](target) or ![alt](target), optionally with a "title"; the text may hold one level of
# brackets and may wrap onto the next line.
_LINK = re.compile(r"\[((?:[^\[\]]|\[[^\[\]]*\])*)\]\(\s*<?([^)\s>]*)>?(?:\s+\"[^\"]*\")?\s*\)")
_EXTERNAL = re.compile(r"^(?:[a-z][a-z0-9+.-]*:|//)", re.I)  # http:, https:, mailto:, ...


def markdown_files():
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _strip_fences(text):
    """The text with every line of a fenced code block blanked (line numbers kept)."""
    out, fence = [], None
    for line in text.split("\n"):
        m = _FENCE.match(line)
        if fence is None and m:
            fence = m.group(1)
            out.append("")
        elif fence is not None:
            if m and m.group(1)[0] == fence[0] and len(m.group(1)) >= len(fence) and not line.strip()[len(m.group(1)):].strip():
                fence = None
            out.append("")
        else:
            out.append(line)
    return "\n".join(out)


def github_slug(heading):
    """GitHub's anchor for a heading's text (before duplicate suffixes)."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link in a heading: its text
    text = re.sub(r"<[^>]+>", "", text).strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


_anchor_cache = {}


def anchors(path):
    """Every heading anchor of a markdown file, with -1, -2, ... for repeated headings."""
    path = path.resolve()
    if path not in _anchor_cache:
        seen, result = {}, set()
        for line in _strip_fences(path.read_text(encoding="utf-8")).split("\n"):
            m = _HEADING.match(line)
            if not m:
                continue
            slug = github_slug(m.group(2))
            n = seen.get(slug, 0)
            seen[slug] = n + 1
            result.add(slug if n == 0 else f"{slug}-{n}")
        _anchor_cache[path] = result
    return _anchor_cache[path]


def links(path):
    """(line, target) of every link outside fenced code blocks and code spans."""
    text = _strip_fences(path.read_text(encoding="utf-8"))
    # a code span is not a link: keep its length and line breaks, drop its brackets
    text = _CODE_SPAN.sub(lambda m: re.sub(r"[^\n]", "x", m.group(0)), text)
    for m in _LINK.finditer(text):
        yield text.count("\n", 0, m.start(2)) + 1, m.group(2)


def broken_links():
    broken = []
    for source in markdown_files():
        for line, target in links(source):
            if not target or _EXTERNAL.match(target):
                continue
            where = f"{source.relative_to(ROOT)}:{line}"
            file_part, _, anchor = target.partition("#")
            dest = (source.parent / unquote(file_part)).resolve() if file_part else source.resolve()
            if not dest.exists():
                broken.append(f"{where}: ({target}): no such file")
                continue
            if not anchor:
                continue
            if dest.suffix.lower() != ".md":
                if not re.fullmatch(r"L\d+(-L\d+)?", anchor):
                    broken.append(f"{where}: ({target}): anchor into a file that is not markdown")
                continue
            if unquote(anchor).lower() not in anchors(dest):
                broken.append(f"{where}: ({target}): no heading with that anchor in {dest.relative_to(ROOT)}")
    return broken


def test_github_slug():
    assert github_slug("How much memory? (`prism experiment scaling`)") == "how-much-memory-prism-experiment-scaling"
    assert (
        github_slug("Every task needs memory: certificates (`remembench certify all [--variant full] --episodes 50`)")
        == "every-task-needs-memory-certificates-remembench-certify-all---variant-full---episodes-50"
    )
    assert github_slug("The switches on all eight lite tasks: 0.41 against 0.36, still far from 0.75") == (
        "the-switches-on-all-eight-lite-tasks-041-against-036-still-far-from-075"
    )
    assert github_slug("Efficiency (`prism bench efficiency --quick`, 1 CPU thread)") == (
        "efficiency-prism-bench-efficiency---quick-1-cpu-thread"
    )
    assert github_slug("a = b + c / d_e") == "a--b--c--d_e"


def test_duplicate_headings_and_fences(tmp_path):
    doc = tmp_path / "x.md"
    doc.write_text("# Notes\n\n## Notes\n\n```bash\n# Notes\n[a](missing.md)\n```\n\n## Notes\n", encoding="utf-8")
    assert anchors(doc) == {"notes", "notes-1", "notes-2"}
    assert list(links(doc)) == []


def test_relative_links_resolve():
    broken = broken_links()
    assert not broken, f"{len(broken)} broken link(s) in README.md / docs/*.md:\n" + "\n".join(broken)
