"""The house rules a search can check: code, tests and docs say what a thing is and why;
its history (issue numbers, commits, hosts, what it used to do) lives in CHANGELOG.md."""

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: Where the rule holds: sources, tests and the docs site; generated results and the
#: notes that feed the next report's "since the previous report" are provenance, not prose.
SEARCHED = ("mmflow_data", "diff_model", "pipelines", "tests", "docs", "README.md")
LEFT_OUT = ("pipelines/results/", "pipelines/notes/")
HISTORY = {
    "an issue number": re.compile(r"(?<![\w&/'\"])#\d{1,3}\b(?!;)|\bissue \d+\b"),
    "a commit hash": re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*\d)[0-9a-f]{7,12}\b"),
    "a host word": re.compile(r"\b(that|a slower|a faster|this) host\b"),
    "what it used to do": re.compile(r"\bused to (?!select\b)\w+|\bthe old\b|\btoday's\b|\bbefore this work\b"),
}


def searched_files() -> list[Path]:
    out = []
    for name in SEARCHED:
        path = REPO / name
        for p in [path] if path.is_file() else sorted(path.rglob("*")):
            rel = p.relative_to(REPO).as_posix()
            if p.suffix in (".py", ".md", ".js") and not rel.startswith(LEFT_OUT) and p != Path(__file__):
                out.append(p)
    return out


def history_in(text: str) -> list[str]:
    """Each history word of ``text``, as 'kind: the words'."""
    return [f"{kind}: {m.group(0)!r}" for kind, rule in HISTORY.items() for m in rule.finditer(text)]


def test_the_rules_find_history():
    found = history_in("as issue #39 asks, at d52f353 on that host; it used to hang with the old pool")
    assert len(found) == 5
    fine = "never used to select; colour '#888', border:1px solid #999; a 2-core machine; 0.070953369 m/s"
    assert history_in(fine) == []


def test_no_history_in_code_tests_or_docs():
    found = [
        f"{p.relative_to(REPO)}:{n}: {hit}"
        for p in searched_files()
        for n, line in enumerate(p.read_text(errors="replace").splitlines(), 1)
        for hit in history_in(line)
    ]
    assert not found, "history belongs in CHANGELOG.md:\n" + "\n".join(found)
