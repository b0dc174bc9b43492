"""The user's documentation names only what exists: modules, files and benchmark scripts that are
in the repository, no placeholders, no retired modules or options (issue 31), and the pages stay
within their line limits.  README.md and docs/**/*.md are checked; docs/experiments/ is the lab
notebook, which records history (retired options and scripts included), and is left out.

Fast: reads text files only, imports nothing of the package.
"""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent.parent

LINE_LIMITS = {"README.md": 160, "docs/walker.md": 250, "docs/results.md": 200}

RETIRED_MODULES = ("control/frame", "control/transverse", "funnels/transverse", "goal/transverse",
                   "funnels/poincare", "goal/sections")
RETIRED_FLAGS = ("--goal-funnel", "--goal-end", "--max-strikes", "--walker-rollouts",
                 "--branch-funnel", "--skip-recovered")
#: a retired build flag that a benchmark script still has as its own option
SCRIPT_FLAGS = {"--max-strikes": "benchmarks/ceiling.py"}

PLACEHOLDER = re.compile(r"\b(HINSIDE|TODO|TBD|FIXME|XXX+)\b|\b[A-Z]{2,}HERE\b")


def _docs() -> list[Path]:
    pages = [ROOT / "README.md"]
    pages += sorted(p for p in (ROOT / "docs").rglob("*.md")
                    if "experiments" not in p.relative_to(ROOT / "docs").parts)
    return pages


def _rel(p: Path) -> str:
    return p.relative_to(ROOT).as_posix()


def _text(p: Path) -> str:
    return p.read_text(encoding="utf-8")


def _logical_lines(text: str) -> list[str]:
    """Lines with shell continuations (a trailing backslash) joined, so that a command split over
    lines is read as one."""
    return re.sub(r"\\\n\s*", " ", text).splitlines()


PAGES = _docs()
IDS = [_rel(p) for p in PAGES]


def test_the_pages_are_found():
    assert "README.md" in IDS and "docs/walker.md" in IDS and "docs/results.md" in IDS
    assert not any(i.startswith("docs/experiments/") for i in IDS)


@pytest.mark.parametrize("page, limit", sorted(LINE_LIMITS.items()))
def test_line_limits(page, limit):
    n = len(_text(ROOT / page).splitlines())
    assert n <= limit, f"{page} has {n} lines, more than {limit}"


def _module_exists(parts: list[str]) -> tuple[bool, list[str]]:
    """The longest prefix of ``parts`` (``lqrtree`` first) that is a package or module, and what
    is left after it (attribute names)."""
    for k in range(len(parts), 0, -1):
        base = ROOT.joinpath(*parts[:k])
        if (base / "__init__.py").is_file() or base.with_suffix(".py").is_file():
            return True, parts[k:]
    return False, parts


def _defines(parts: list[str], name: str) -> bool:
    base = ROOT.joinpath(*parts)
    src = base / "__init__.py" if base.is_dir() else base.with_suffix(".py")
    return re.search(rf"\b{re.escape(name)}\b", src.read_text(encoding="utf-8")) is not None


@pytest.mark.parametrize("page", PAGES, ids=IDS)
def test_dotted_module_references_exist(page):
    missing = []
    for ref in sorted(set(re.findall(r"\blqrtree(?:\.[A-Za-z_][A-Za-z0-9_]*)+", _text(page)))):
        parts = ref.split(".")
        ok, rest = _module_exists(parts)
        # the longest module prefix must exist, and define the first name after it
        if not ok or rest and not _defines(parts[:len(parts) - len(rest)], rest[0]):
            missing.append(ref)
    assert not missing, f"{_rel(page)} names what the package does not have: {missing}"


_PATH = re.compile(r"(?<![\w./-])((?:lqrtree|tests|benchmarks|docs)/[\w./*{},-]*[\w}*])")
_BACKTICKED = re.compile(r"`([\w-]+(?:/[\w.-]+)+)`")


def _candidates(text: str) -> set[str]:
    """Repository paths a page names: ``lqrtree/...``, ``tests/...``, ``benchmarks/...``, and any
    backticked ``x/y.py`` (relative to ``lqrtree/``, ``benchmarks/`` or the root)."""
    found = set(_PATH.findall(text))
    found |= {m for m in _BACKTICKED.findall(text) if m.endswith(".py")}
    return {f.rstrip(".") for f in found}


def _path_exists(ref: str) -> bool:
    ref = ref.split("::")[0]
    for base in (ROOT, ROOT / "lqrtree", ROOT / "benchmarks"):
        p = base / ref
        if p.exists() or p.with_suffix(".py").is_file():
            return True
    return False


@pytest.mark.parametrize("page", PAGES, ids=IDS)
def test_file_references_exist(page):
    # globs and brace lists (``results/goal_funnel_*.json``, ``a.{png,gif}``) name several files
    refs = {r for r in _candidates(_text(page)) if not set("*{}") & set(r)}
    missing = sorted(r for r in refs if not _path_exists(r))
    assert not missing, f"{_rel(page)} names files that are not in the repository: {missing}"


@pytest.mark.parametrize("page", PAGES, ids=IDS)
def test_benchmark_scripts_exist(page):
    scripts = set(re.findall(r"\bbenchmarks/[\w/]+\.py\b", _text(page)))
    missing = sorted(s for s in scripts if not (ROOT / s).is_file())
    assert not missing, f"{_rel(page)} names benchmark scripts that do not exist: {missing}"


@pytest.mark.parametrize("page", PAGES, ids=IDS)
def test_no_placeholders(page):
    bad = [(i + 1, m.group(0)) for i, line in enumerate(_text(page).splitlines())
           for m in PLACEHOLDER.finditer(line)]
    assert not bad, f"{_rel(page)} has placeholders (line, text): {bad}"


@pytest.mark.parametrize("page", PAGES, ids=IDS)
def test_no_retired_modules(page):
    text = _text(page)
    bad = []
    for mod in RETIRED_MODULES:
        dotted = mod.replace("/", ".")
        if re.search(rf"(?<![\w]){re.escape(mod)}(?:\.py)?\b", text) or \
                re.search(rf"\blqrtree\.{re.escape(dotted)}\b", text) or \
                re.search(rf"`{re.escape(dotted)}[`.]", text):
            bad.append(mod)
    assert not bad, f"{_rel(page)} names retired modules (issue 31; docs/experiments/retired.md): {bad}"


@pytest.mark.parametrize("page", PAGES, ids=IDS)
def test_no_retired_flags(page):
    bad = []
    for n, line in enumerate(_logical_lines(_text(page)), 1):
        for flag in RETIRED_FLAGS:
            if not re.search(rf"{re.escape(flag)}(?![\w-])", line):
                continue
            script = SCRIPT_FLAGS.get(flag)
            if script and script in line:
                continue                      # that script's own option, not the build's
            bad.append((n, flag))
    assert not bad, f"{_rel(page)} names retired options (issue 31; docs/experiments/retired.md): {bad}"


def test_the_retired_names_are_the_ones_recorded():
    """The lab notes keep one record of every retired choice, and the modules the docs may name
    instead (e.g. the hybrid level's ``hybrid_rho``) exist."""
    retired = _text(ROOT / "docs" / "experiments" / "retired.md")
    for name in ("fbf3f5f", *RETIRED_FLAGS[:2], "--walker-rollouts", "--max-strikes",
                 "--skip-recovered", "impact_clock", "outside_fallback", "Falsification of walker"):
        assert name in retired, name
    assert _defines(["lqrtree", "funnels", "hybrid"], "hybrid_rho")
