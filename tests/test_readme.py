"""The manual's shell examples run as shown, and the figures it quotes beside them are what they print.

The manual is README.md (the front page) and the pages of the site, docs/*.md (mkdocs.yml). Every
```bash (or ```console) block of each page has an HTML comment right above it (invisible on GitHub
and in the site) that says what this test does with it:

    <!-- readme-test: run
    skip 2: why line 2 is not run
    slow 3: why line 3 runs only with `pytest -m slow` (over ~20 s)
    check 1 "m = {} kg" physical.mass_kg
    check 1 "| mass [kg] | {_} | {} |" recovered.mass_kg tol=0.5%
    -->

or ``<!-- readme-test: skip: why -->`` for a block that is not run at all (installing from the
network, placeholders for the user's own files). The "run" blocks of a page are run in
page order, line by line, in one temporary folder of that page's own that holds a copy of ``data/``
(what a clone has beside the README) and of the two folders of ``tests/data/`` the manual runs
(``CLONE_FOLDERS``: another lab's drive, a second independent rig), each line as a fresh ``nanocal`` process (``# comments`` dropped, globs
expanded as a shell would). A ``check N "template" path`` compares the number the page shows
at ``{}`` — in the block's comments or in the prose after it, up to the next block or heading —
with the value at ``path`` in the JSON results of the block's N-th command (its ``--json``
output, or the ``results`` of the run.json of the report folder it wrote; ``path*1e3`` scales).
``{_}`` stands for any number that is not checked. The "slow" lines (and their checks) run in
a test of their own, marked slow, each block in a fresh folder: `pytest -m slow tests/test_readme.py`.
The tolerance is one unit in the last digit the page shows (2.4786 -> 1e-4), or ``tol=X%`` of the
value. No number is written in this test: the pages are the only place the quoted figures live.
"""

from __future__ import annotations

import glob
import json
import math
import re
import shlex
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from tests.helpers import REPO, run_cli

README = REPO / "README.md"
DOCS = REPO / "docs"
#: the manual's pages: the front page, then the site's pages (docs/pending/ holds drafts, not pages)
PAGES = [README, *sorted(DOCS.glob("*.md"))]
MAX_README_LINES = 260  # the front page stays a front page; the rest of the manual is the site
COMMAND_TIMEOUT_S = 900
#: the folders of a clone that the pages' examples read, copied into each page's folder at the same place
CLONE_FOLDERS = ("data", "tests/data/independent_drive2", "tests/data/independent_rig2")

_MARK = re.compile(r"<!--\s*readme-test:\s*(run|skip)\b(.*?)-->\s*\n```(bash|console)\n(.*?)```", re.S)
_FENCE = re.compile(r"^```(bash|console)\s*$", re.M)
_CHECK = re.compile(r'^check\s+(\d+)\s+"(.*)"\s+(\S+?)(?:\s+tol=([\d.]+)%)?\s*$')
_SKIP = re.compile(r"^(skip|slow)\s+(\d+)\s*:\s*(.+)$")
# a number as the README writes it: optional sign (also the typographic minus), digit groups of three
# separated by a space (129 460), decimals, exponent
_NUMBER = r"[+\-−]?(?:\d{1,3}(?: \d{3})+(?!\d)|\d+)(?:\.\d+)?(?:e[+\-−]?\d+)?"


@dataclass
class Check:
    command: int  # 1-based index of the command line in the block
    template: str
    path: str
    rel_tol: float | None


@dataclass
class Block:
    page: str  # the page's path in the repository (README.md, docs/....md)
    index: int  # 1-based among the page's shell blocks
    line: int  # line of the page where the block starts
    mode: str  # run | skip
    reason: str  # for skip
    commands: list[str]  # the command lines (comments kept)
    skipped: dict[int, str] = field(default_factory=dict)  # command index -> reason
    slow: dict[int, str] = field(default_factory=dict)  # command index -> reason (run with -m slow)
    checks: list[Check] = field(default_factory=list)
    context: str = ""  # the block and the prose after it, where quoted figures are looked up

    @property
    def name(self) -> str:
        return f"{self.page}-block{self.index}-line{self.line}"

    @property
    def where(self) -> str:
        return f"{self.page} line {self.line}"


def _command_lines(body: str) -> list[str]:
    """The block's commands: one per line, a trailing backslash continues it; comment lines dropped."""
    out, cur = [], ""
    for raw in body.splitlines():
        line = raw.rstrip()
        if line.startswith("$ "):
            line = line[2:]
        if not cur and (not line.strip() or line.lstrip().startswith("#")):
            continue
        if line.endswith("\\"):
            cur += line[:-1] + " "
            continue
        out.append(cur + line)
        cur = ""
    return out


def parse_page(text: str, page: str = "README.md") -> list[Block]:
    blocks = []
    for i, m in enumerate(_MARK.finditer(text), 1):
        mode, directives, _, body = m.groups()
        start = m.start(4)
        nxt = re.search(r"^(```|#{1,6} )", text[m.end():], re.M)
        prose = text[m.end(): m.end() + (nxt.start() if nxt else len(text))]
        b = Block(page, i, text.count("\n", 0, start), mode, "", _command_lines(body), context=body + "\n" + prose)
        for d in (ln.strip() for ln in directives.strip().splitlines()):
            if not d:
                continue
            if mode == "skip" and not b.reason:
                b.reason = d.lstrip(":").strip()
            elif (c := _CHECK.match(d)):
                b.checks.append(Check(int(c[1]), c[2], c[3], float(c[4]) / 100 if c[4] else None))
            elif (s := _SKIP.match(d)):
                (b.skipped if s[1] == "skip" else b.slow)[int(s[2])] = s[3]
            else:
                raise AssertionError(f"{b.where}: readme-test directive not understood: {d!r}")
        blocks.append(b)
    return blocks


def _page_name(path: Path) -> str:
    return path.relative_to(REPO).as_posix()


BLOCKS = [b for p in PAGES for b in parse_page(p.read_text("utf-8"), _page_name(p))]
RUN_BLOCKS = [b for b in BLOCKS if b.mode == "run"]
SLOW_BLOCKS = [b for b in RUN_BLOCKS if b.slow]


def _number(text: str) -> float:
    return float(text.replace("−", "-").replace(" ", ""))


def _last_digit(text: str) -> float:
    """One unit in the last digit shown: 2.4786 -> 1e-4, 25 398.6 -> 0.1, 138457 -> 1, 1e-09 -> 1e-9."""
    mant, _, exp = text.replace("−", "-").replace(" ", "").lower().partition("e")
    decimals = len(mant.partition(".")[2])
    return 10.0 ** (-decimals + (int(exp) if exp else 0))


def quoted(block: Block, template: str) -> str:
    """The number the page shows at ``{}`` of ``template`` in the block or the prose after it."""
    parts = []
    for piece in re.split(r"(\{\}|\{_\})", template):
        if piece == "{}":
            parts.append(f"({_NUMBER})")
        elif piece == "{_}":
            parts.append(_NUMBER)
        else:  # literal text; any run of white space also matches a line break of the prose
            parts.append(r"\s+".join(re.escape(w) for w in re.split(r"\s+", piece)))
    pattern = "".join(parts)
    found = re.findall(pattern, block.context)
    assert len(found) == 1, f"{block.where}: {template!r} found {len(found)} times beside the block"
    return found[0]


def json_value(obj, path: str) -> float:
    path, _, scale = path.partition("*")
    for key, index, name in re.findall(r'\["([^"]+)"\]|\[(\d+)\]|([^.\[\]]+)', path):
        obj = obj[key] if key else obj[int(index)] if index else obj[name]
    return float(obj) * (float(scale) if scale else 1.0)


def argv_of(line: str, cwd: Path) -> list[str]:
    """The arguments a shell would pass: comments dropped, globs expanded (sorted) in ``cwd``."""
    words = shlex.split(line, comments=True)
    assert words and words[0] == "nanocal", f"an example of the manual that is not a nanocal command: {line!r}"
    args = []
    for w in words[1:]:
        if any(ch in w for ch in "*?["):
            hits = sorted(glob.glob(w, root_dir=cwd))
            assert hits, f"{line!r}: {w} matches no file"
            args += hits
        else:
            args.append(w)
    return args


def _results(proc, cwd: Path, before: set[Path]):
    """The command's JSON results: its --json output, else the run.json of the report folder it made."""
    if proc.stdout.lstrip().startswith("{"):
        return json.loads(proc.stdout)
    new = sorted(set((cwd / "reports").glob("*/run.json")) - before)
    assert len(new) == 1, f"expected one new report folder, found {new}"
    return json.loads(new[0].read_text("utf-8"))["results"]


def _copy_clone_folders(dest: Path) -> None:
    for rel in CLONE_FOLDERS:
        shutil.copytree(REPO / rel, dest / rel)


@pytest.fixture(scope="module")
def page_dirs(tmp_path_factory):
    """One folder per page, laid out as a clone has it beside the README: data/ (the example records)
    and the CLONE_FOLDERS of tests/data/ the manual's examples read."""
    made: dict[str, Path] = {}

    def folder(page: str) -> Path:
        if page not in made:
            d = tmp_path_factory.mktemp(re.sub(r"\W+", "-", page))
            _copy_clone_folders(d)
            made[page] = d
        return made[page]

    return folder


@pytest.mark.parametrize("path", PAGES, ids=_page_name)
def test_every_shell_block_is_marked(path: Path):
    """A new example cannot be forgotten: each bash/console block of a page says run or skip (and why)."""
    text = path.read_text("utf-8")
    blocks = [b for b in BLOCKS if b.page == _page_name(path)]
    n_fences = len([m for m in _FENCE.finditer(text)])
    assert n_fences == len(blocks), (f"{_page_name(path)}: {n_fences} bash/console blocks but {len(blocks)} with a "
                                     "<!-- readme-test: run|skip --> comment right above")
    for b in blocks:
        assert b.mode == "run" or b.reason, f"{b.where}: a skipped block says why"
        for n in list(b.skipped) + list(b.slow) + [c.command for c in b.checks]:
            assert 1 <= n <= len(b.commands), f"{b.where}: no command {n} in the block"
        assert not set(b.skipped) & set(b.slow), f"{b.where}: a line both skipped and slow"
        assert not set(b.skipped) & {c.command for c in b.checks}, f"{b.where}: a check on a skipped line"


def test_the_readme_is_a_front_page():
    """The README stays short: what nanocal is, set-up, the tour, your own stage, links into the site."""
    n = len(README.read_text("utf-8").splitlines())
    assert n <= MAX_README_LINES, f"README.md has {n} lines, over {MAX_README_LINES}: move the detail into docs/"
    assert len(PAGES) > 1, "no page of the site under docs/"


def test_every_page_is_in_the_site_and_every_link_of_the_readme_exists():
    """mkdocs.yml's nav names every docs/*.md page and only pages that exist; the README's links into
    the repository (docs/..., data/...) point at files a clone has."""
    nav = (REPO / "mkdocs.yml").read_text("utf-8").partition("\nnav:")[2]
    assert nav, "mkdocs.yml has no nav"
    named = set(re.findall(r"([\w./-]+\.md)\s*$", nav, re.M))
    pages = {p.name for p in DOCS.glob("*.md")}
    assert named == pages, f"in the nav, not in docs/: {sorted(named - pages)}; in docs/, not in the nav: {sorted(pages - named)}"
    text = README.read_text("utf-8")
    links = re.findall(r"\]\(((?!https?:|#)[^)#\s]+)", text)
    assert links, "the README links to no page of the manual"
    missing = [ln for ln in links if not (REPO / ln).exists()]
    assert not missing, f"README links to files a clone lacks: {missing}"


def _run_block(block: Block, workdir: Path, lines: set[int]) -> None:
    """Run the block's ``lines`` in order in ``workdir``, then check what the page quotes for them."""
    results = {}
    for i, line in enumerate(block.commands, 1):
        if i not in lines:
            continue
        before = set((workdir / "reports").glob("*/run.json"))
        p = run_cli(argv_of(line, workdir), workdir, timeout=COMMAND_TIMEOUT_S)
        assert p.returncode == 0, f"{block.where}: `{line}` exited {p.returncode}\n{p.stderr[-3000:]}"
        if any(c.command == i for c in block.checks):
            results[i] = _results(p, workdir, before)
    for c in block.checks:
        if c.command not in lines:
            continue
        text = quoted(block, c.template)
        want = _number(text)
        got = json_value(results[c.command], c.path)
        tol = c.rel_tol * abs(got) if c.rel_tol is not None else _last_digit(text) * (1 + 1e-9)
        assert math.isfinite(got) and abs(got - want) <= tol, (
            f"{block.where}: quotes {text} for {c.template!r}, `{block.commands[c.command - 1]}` gives "
            f"{c.path} = {got!r} (tolerance {tol:g})")


@pytest.mark.parametrize("block", RUN_BLOCKS, ids=lambda b: b.name)
def test_readme_block_runs_and_prints_what_the_readme_quotes(block: Block, page_dirs):
    """Every line that is neither skipped nor slow, in page order in the page's one folder."""
    _run_block(block, page_dirs(block.page), set(range(1, len(block.commands) + 1)) - set(block.skipped) - set(block.slow))


@pytest.mark.slow
@pytest.mark.parametrize("block", SLOW_BLOCKS, ids=lambda b: b.name)
def test_readme_slow_lines_run_and_print_what_the_readme_quotes(block: Block, tmp_path: Path):
    _copy_clone_folders(tmp_path)
    _run_block(block, tmp_path, set(block.slow))


def test_bring_your_own_csv_options_exist():
    """The reading options the manual's "Bring your own CSV" section lists are options of identify."""
    text = (DOCS / "data.md").read_text("utf-8")
    m = re.search(r"^## Bring your own CSV\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    assert m, "docs/data.md has no 'Bring your own CSV' section"
    named = set(re.findall(r"^- `(--[a-z][a-z-]+)", m.group(1), re.M))
    assert named, "the section names no option"
    help_text = run_cli(["identify", "--help"], check_rc=0).stdout
    missing = sorted(o for o in named if o not in help_text)
    assert not missing, f"options named in 'Bring your own CSV' that `nanocal identify --help` lacks: {missing}"


def test_readme_and_help_send_no_one_to_files_a_clone_lacks():
    """The clone has no shared/ folder: no page of the manual, the site's configuration or any --help names it."""
    for path in [*PAGES, REPO / "mkdocs.yml"]:
        hit = re.search(r"shared/|\.\./shared|CONTRACT\b|DESIGN\b", path.read_text("utf-8"))
        assert not hit, f"{_page_name(path)} names {hit.group(0)!r}, which a clone lacks"
    top = run_cli(["--help"], check_rc=0).stdout
    commands = re.findall(r"^\s+([a-z][a-z-]+)\s", top.partition("Commands:")[2], re.M)
    assert len(commands) >= 11, top
    for name in commands:
        h = run_cli([name, "--help"], check_rc=0).stdout
        assert not re.search(r"shared/|CONTRACT\b|DESIGN\b|thesis\.md", h), f"nanocal {name} --help names a missing file"
