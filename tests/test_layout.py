"""The repository read as files: module imports without cycles, no reference outside it, no dead links."""

import ast
import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = {"cortexwarp": ROOT / "cortexwarp", "cortexwarp.kernels": ROOT / "kernels"}


def package_modules() -> dict[str, Path]:
    """Every module of the package and its kernels, by dotted name (the installed names)."""
    modules = {}
    for package, folder in PACKAGES.items():
        for path in folder.rglob("*.py"):
            parts = list(path.relative_to(folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            name = ".".join([package, *parts])
            if name.startswith("cortexwarp.kernels") and package == "cortexwarp":
                continue  # an installed copy, if any: the checkout's kernels/ is the source
            modules[name] = path
    return modules


def imports_of(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The package modules ``name`` imports anywhere in its file (function-level imports included)."""
    is_package = path.name == "__init__.py"
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_package else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            candidates = [target] + [f"{target}.{alias.name}" for alias in node.names]
        elif isinstance(node, ast.Import):
            candidates = [alias.name for alias in node.names]
        else:
            continue
        found.update(c for c in candidates if c in modules and c != name)
    # Importing a module imports its parent packages first; only the leaves matter for a cycle.
    return {m for m in found if not (m in PACKAGES and m != name)}


def test_no_import_cycles():
    modules = package_modules()
    graph = {name: imports_of(name, path, modules) for name, path in modules.items()}
    cycles = []

    def visit(node, path, on_path):
        for nxt in sorted(graph[node]):
            if nxt in on_path:
                cycles.append(path[path.index(nxt):] + [nxt])
            elif nxt not in done:
                visit(nxt, path + [nxt], on_path | {nxt})
        done.add(node)

    done: set[str] = set()
    for start in sorted(graph):
        if start not in done:
            visit(start, [start], {start})
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)
    assert "cortexwarp.device" in graph["cortexwarp.simulation"]
    assert "cortexwarp.device" in graph["cortexwarp.measure"]


# Built in pieces, so that this file does not itself hold what it looks for.
OUTSIDE = ("shared" + "/spec", r"\.\./shared", "/work" + "/shared", "model" + " contract", r"\bthe " + r"spec\b")
TEXT_SUFFIXES = {".py", ".md", ".toml", ".txt", ".cfg", ".ini", ".yml", ".yaml", ".json", ".jsonl", ".sh", ""}


def tracked_files() -> list[Path]:
    """The repository's files: git's list where there is one, else every file outside caches and virtual environments."""
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
        return [ROOT / name for name in out.decode().split("\0") if name]
    except (OSError, subprocess.CalledProcessError):
        skip = {".git", ".venv", "venv", "__pycache__", ".pytest_cache", "build", "runs"}
        return [p for p in ROOT.rglob("*") if p.is_file() and not skip.intersection(p.relative_to(ROOT).parts)]


def test_nothing_refers_outside_the_repository():
    found = []
    for path in tracked_files():
        if path.suffix not in TEXT_SUFFIXES or not path.is_file():
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for needle in OUTSIDE:
            match = re.search(needle, text, flags=re.I)
            if match:
                line = text.count("\n", 0, match.start()) + 1
                found.append(f"{path.relative_to(ROOT)}:{line}: {match.group()!r}")
    assert not found, "references to files outside the repository (point them at docs/model.md):\n" + "\n".join(found)


def markdown_links(path: Path) -> list[str]:
    """The relative link targets of a Markdown file, without their #fragments (code spans and blocks skipped)."""
    text = re.sub(r"```.*?```", "", path.read_text(encoding="utf-8"), flags=re.S)
    text = re.sub(r"`[^`\n]*`", "", text)
    targets = re.findall(r"\]\(([^)\s]+)\)", text)
    return [t.split("#")[0] for t in targets if not re.match(r"[a-z]+:", t) and not t.startswith("#")]


def test_every_linked_page_exists():
    pages = [ROOT / "README.md", ROOT / "benchmarks" / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    assert (ROOT / "docs" / "README.md") in pages, "docs/README.md, the docs index, is missing"
    missing = [
        f"{page.relative_to(ROOT)} -> {target}"
        for page in pages
        for target in markdown_links(page)
        if not (page.parent / target).exists()
    ]
    assert not missing, "links to files that do not exist:\n" + "\n".join(missing)
    index = {(ROOT / "docs" / t).resolve() for t in markdown_links(ROOT / "docs" / "README.md")}
    readme = {(ROOT / t).resolve() for t in markdown_links(ROOT / "README.md")}
    assert (ROOT / "docs" / "README.md").resolve() in readme, "README.md does not link the docs index"
    assert (ROOT / "docs" / "model.md").resolve() in index


def test_the_license_file_matches_the_package_metadata():
    import tomllib

    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["license"]
    text = (ROOT / "LICENSE").read_text()
    assert declared == "MIT" and text.startswith("MIT License")
    assert "the cortexwarp authors" in text


def test_cited_sections_exist():
    # "docs/model.md, *The step*": the page must have a heading that starts with the section's name.
    cited = re.compile(r"([A-Za-z0-9_-]+\.md)\)?`*, \*([^*\n]+)\*")
    pages = {p.name: p for p in [*(ROOT / "docs").glob("*.md"), ROOT / "benchmarks" / "README.md"] if p.name != "README.md"}
    missing = []
    for path in tracked_files():
        if path.suffix not in {".py", ".md"} or not path.is_file():
            continue
        for name, section in cited.findall(path.read_text(encoding="utf-8")):
            if name not in pages:
                continue
            headings = [line.lstrip("#").strip().lower() for line in pages[name].read_text().splitlines() if line.startswith("#")]
            if not any(h.startswith(section.lower()) for h in headings):
                missing.append(f"{path.relative_to(ROOT)}: {name}, *{section}*")
    assert not missing, "cited sections that the page does not have:\n" + "\n".join(missing)
