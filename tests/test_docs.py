"""The documents stay short, linked and in the project's own words: README.md and BENCHMARKS.md within their sizes,
README.md opening with the two set-up commands that .ci/run relies on, every relative Markdown link pointing at a
file that exists, and no tracked text file naming the machinery that runs the work, or issue numbers."""

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
README_MAX_BYTES = 15_000
BENCHMARKS_MAX_BYTES = 40_000
SETUP = ("pip install -e . && python train.py --config configs/post_train.py:tiny --workdir runs/tiny",
         'pip install -e ".[test]" && python -m pytest -q -n 2 --dist worksteal')

# Built from pieces so that this file does not match itself.
FORBIDDEN = {
    "the word for a working period": re.compile(r"\bse" + r"ssions?\b", re.IGNORECASE),
    "the word for a machine loan": re.compile(r"\ble" + r"as(e|es|ed|ing)\b", re.IGNORECASE),
    "the name of the machine tool": re.compile(r"\bdevice\s+to" + r"ols?\b", re.IGNORECASE),
    "an ordinal name of a working period": re.compile(r"\b[a-z]+(st|nd|rd|th)[- ]se" + r"ssion", re.IGNORECASE),
    "an issue number": re.compile(r"(?<![\w&#/])#[0-9]{1,4}\b"),
}
# Uses of those spellings that are other things' names: pytest's fixture scope, a profiler trace's stream names.
ALLOWED = re.compile(r"scope=\"se" + r"ssion\"|Stream #[0-9]+")
MARKDOWN_LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def _documents() -> list[Path]:
    return [ROOT / "README.md", ROOT / "BENCHMARKS.md", *sorted((ROOT / "docs").glob("*.md"))]


def test_readme_and_benchmarks_stay_within_their_sizes():
    assert (ROOT / "README.md").stat().st_size <= README_MAX_BYTES, "README.md: move detail to docs/*.md"
    assert (ROOT / "BENCHMARKS.md").stat().st_size <= BENCHMARKS_MAX_BYTES, "BENCHMARKS.md: keep the best figures only"


def test_readme_opens_with_the_two_set_up_commands():
    lines = [line for line in (ROOT / "README.md").read_text().splitlines() if line.strip()]
    assert lines[:5] == ["# cronus_jax", "```bash", *SETUP, "```"]


def test_relative_links_of_the_documents_point_at_existing_files():
    missing = []
    for document in _documents():
        for target in MARKDOWN_LINK.findall(document.read_text()):
            path = target.split("#", 1)[0]
            if not path or re.match(r"^[a-z][a-z0-9+.-]*:", path):  # an anchor in the same file, or a URL
                continue
            if not (document.parent / path).exists():
                missing.append(f"{document.relative_to(ROOT)}: {target}")
    assert not missing, "links to missing files:\n" + "\n".join(missing)


def test_tracked_text_files_speak_only_of_the_project():
    tracked = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    found = []
    for name in tracked.decode().split("\0"):
        path = ROOT / name
        if not name or name.startswith(".ci/") or not path.is_file():
            continue
        data = path.read_bytes()
        if b"\0" in data[:8192]:
            continue  # binary
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            continue
        for number, line in enumerate(text.splitlines(), 1):
            line = ALLOWED.sub("", line)
            for what, pattern in FORBIDDEN.items():
                match = pattern.search(line)
                if match:
                    found.append(f"{name}:{number}: {what} ({match.group(0)!r})")
    assert not found, "\n".join(found)
