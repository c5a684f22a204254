"""The repository as a reader meets it: every path it names exists, nothing points outside it, no tracker
words, the trainers' banner names what a copy needs, docs/performance.md's cost table agrees with the committed
studies, and README's install line is the one recipe every page gives. Scope: the code (*.py, *.sh, .ci/run), README.md and every markdown page; run records (json, csv,
log) are data as written when they ran and are not read here."""
import ast
import functools
import glob
import json
import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The repository's folders; a path that starts with one of them must exist.
TOP_DIRS = ("docs", "benchmarks", "investigations", "experts", "tests", ".ci")
SKIP_DIRS = {".git", "runs", "data", "__pycache__", ".pytest_cache", ".ruff_cache", "venv", ".venv"}


def project_files(root=ROOT):
    """README.md, the markdown pages and the code, as relative paths."""
    out = []
    for path, dirs, files in os.walk(root):
        dirs[:] = sorted(d for d in dirs if d not in SKIP_DIRS and not os.path.isfile(os.path.join(path, d, "pyvenv.cfg")))
        rel = os.path.relpath(path, root)
        for name in sorted(files):
            if name.endswith((".md", ".py", ".sh")) or (rel, name) == (".ci", "run") or \
                    (rel == "." and name.startswith("requirements") and name.endswith(".txt")):
                out.append(os.path.normpath(os.path.join(rel, name)))
    return out


def slug(heading):
    """GitHub's anchor of a markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*_]|\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(path):
    with open(path, encoding="utf-8") as f:
        text = re.sub(r"```.*?```", "", f.read(), flags=re.S)
    seen, out = {}, set()
    for h in re.findall(r"^#{1,6}\s+(.*?)\s*#*\s*$", text, flags=re.M):
        s = slug(h)
        out.add(s if s not in seen else f"{s}-{seen[s]}")
        seen[s] = seen.get(s, 0) + 1
    return out


LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
# a path into one of TOP_DIRS, not part of a longer path (runs/x/docs/...), not a git object (COMMIT:path)
MENTION = re.compile(r"(?<![\w./:\\-])((?:%s)/[\w./*<>{}$…-]*)(?![\w\\])" % "|".join(re.escape(d) for d in TOP_DIRS))
OUTPUT = re.compile(r"(?:--out|--export|--md|--json|--runs-dir|>)[ =]$")  # a path a command writes
AS_OF = re.compile(r"<!-- paths as of ([0-9a-f, ]+)")  # a record page: it names the paths of these commits
OUTSIDE = re.compile(r"\.\./shared|(?<![\w.~])/(?:root|work|home|Users|mnt|srv)/")


def pattern_prefix(ref):
    """A path with a placeholder (docs/<page>.md, experts/FILE, docs/*.md, runs/...): the part before it."""
    parts = ref.split("/")
    for i, part in enumerate(parts):
        if re.search(r"[<{…*$]|\.\.\.", part) or re.fullmatch(r"[A-Z][A-Z0-9_]+", part.split(".")[0]):
            return "/".join(parts[:i]), part
    return ref, None


@functools.lru_cache(maxsize=None)
def git_tree(root, commit):
    """The paths of `commit`, or None where this clone lacks the commit (a --depth 1 clone) or git."""
    try:
        if subprocess.run(["git", "-C", root, "cat-file", "-e", f"{commit}^{{commit}}"], capture_output=True).returncode:
            return None
        return subprocess.run(["git", "-C", root, "ls-tree", "-r", "--name-only", commit], capture_output=True,
                              text=True, check=True).stdout.split("\n")
    except (OSError, subprocess.CalledProcessError):
        return None


def in_git(root, commit, ref):
    """Whether `ref` existed at `commit` (True where that cannot be checked here)."""
    tree = git_tree(root, commit)
    return tree is None or any(t == ref or t.startswith(ref.rstrip("/") + "/") for t in tree)


def rendered_at(root, files):
    """{preamble: page}: a page's "Written by" command renders --preamble FILE into --md PAGE, so FILE's links
    are relative to PAGE."""
    out = {}
    for rel in files:
        if rel.endswith(".md"):
            with open(os.path.join(root, rel), encoding="utf-8") as f:
                for cmd in re.findall(r"Written by `([^`]*)`", f.read()):
                    pre, md = re.search(r"--preamble (\S+)", cmd), re.search(r"--md (\S+)", cmd)
                    if pre and md:
                        out[os.path.normpath(pre.group(1))] = os.path.normpath(md.group(1))
    return out


def dead_references(root=ROOT):
    """[(file, reference, why)] for links and path mentions that lead nowhere or outside the repository."""
    dead, files = [], [f for f in project_files(root) if f != os.path.join("tests", "test_repository.py")]
    preambles = rendered_at(root, files)
    for rel in files:
        path = os.path.join(root, rel)
        with open(path, encoding="utf-8") as f:
            text = f.read()
        for m in OUTSIDE.finditer(text):
            line = text[text.rfind("\n", 0, m.start()) + 1:text.find("\n", m.end())]
            dead.append((rel, line.strip()[:120], "refers outside the repository"))
        if rel.endswith(".md"):
            base = os.path.dirname(os.path.join(root, preambles.get(rel, rel)))
            for target in LINK.findall(re.sub(r"```.*?```", "", text, flags=re.S)):
                if re.match(r"[a-z]+:", target):  # https:, mailto:
                    continue
                file, _, anchor = target.partition("#")
                dest = os.path.normpath(os.path.join(base, file)) if file else os.path.join(root, preambles.get(rel, rel))
                if not (dest + os.sep).startswith(os.path.join(root, "")):
                    dead.append((rel, target, "leads outside the repository"))
                elif not os.path.exists(dest):
                    dead.append((rel, target, "no such file"))
                elif anchor and dest.endswith(".md") and anchor not in anchors(dest):
                    dead.append((rel, target, "no such heading"))
        mentions = [(m.group(1).split("::")[0].rstrip(".,;:'\"`)"), bool(OUTPUT.search(text[max(0, m.start() - 12):m.start()])))
                    for m in MENTION.finditer(text)]
        written = [ref for ref, out in mentions if out]  # under a --plots folder: only its figures
        as_of = [c for m in AS_OF.finditer(text) for c in re.split(r"[, ]+", m.group(1)) if len(c) >= 7]
        for ref, _ in mentions:
            prefix, placeholder = pattern_prefix(ref)
            if placeholder and "*" in placeholder and glob.glob(os.path.join(root, ref)):
                continue
            check = prefix if not placeholder else prefix if "/" in ref[len(prefix) + 1:] or prefix else ""
            if not check or os.path.exists(os.path.join(root, check)):
                continue
            if any(check == w or check.startswith(w.rstrip("/") + "/") for w in written):
                continue  # this page's own commands write it
            if any(in_git(root, commit, check) for commit in as_of):
                continue
            dead.append((rel, ref, "no such path"))
    return dead


def test_every_path_the_project_names_exists_and_none_leads_outside():
    assert dead_references() == []


def test_the_path_check_finds_dead_links_mentions_anchors_and_outside_paths(tmp_path):
    """The check above, on a small tree with one of each kind of dead reference, and their live twins."""
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "a.md").write_text("# Title\n\n## The format (v1)\n")
    (tmp_path / "README.md").write_text(
        "[ok](docs/a.md) [ok](docs/a.md#the-format-v1) see `docs/a.md` and docs/*.md, `docs/<page>.md`\n"
        "[dead](docs/b.md) [dead anchor](docs/a.md#no-such) `docs/c.md` ../shared/REFERENCE.md /root/data.npz\n"
        "[up](../x.md) `git show 1234567:docs/gone.md` runs/study/docs/x.md\n")
    got = {(ref, why) for _, ref, why in dead_references(str(tmp_path))}
    assert got == {("docs/b.md", "no such file"), ("docs/b.md", "no such path"), ("docs/a.md#no-such", "no such heading"),
                   ("docs/c.md", "no such path"), ("../x.md", "leads outside the repository")} | \
        {(ref, why) for ref, why in got if why == "refers outside the repository"}
    assert sum(why == "refers outside the repository" for _, why in got) == 1  # one line holds both


TRACKER = re.compile(r"\bissues? #?\d+", re.I)
UPSTREAM_ISSUE = re.compile(r"D4RL(?:'s GitHub)? issue #\d+")  # an upstream repository's issue, not ours


def test_no_tracker_words():
    """A user never sees the project's tracker: pages and code say what was done and where its record is."""
    found = []
    for rel in project_files():
        with open(os.path.join(ROOT, rel), encoding="utf-8") as f:
            for i, line in enumerate(f, 1):
                if TRACKER.search(UPSTREAM_ISSUE.sub("", line)) and rel != "tests/test_repository.py":
                    found.append(f"{rel}:{i}: {line.strip()[:100]}")
    assert found == []


PLACEHOLDER = re.compile(r"\{\{\s*\w+\s*\}\}|\bTODO\b|\bTBD\b|\bXXX\b")


def test_no_placeholders_in_the_pages():
    """Every number on a page was measured: no template slots ({{T_x}}), TODO, TBD or XXX left in a page."""
    found = []
    for rel in project_files():
        if rel.endswith(".md"):
            with open(os.path.join(ROOT, rel), encoding="utf-8") as f:
                found += [f"{rel}:{i}: {ln.strip()[:100]}" for i, ln in enumerate(f, 1) if PLACEHOLDER.search(ln)]
    assert found == []


def names_above_banner_defined_below(path):
    """The module-level names the part above the banner uses that are defined below it."""
    with open(path) as f:
        src = f.read()
    banner = src.splitlines().index(next(ln for ln in src.splitlines() if ln.startswith("# Infrastructure"))) + 1
    body = ast.parse(src).body
    below = set()
    for n in body:
        if n.lineno > banner:
            if isinstance(n, (ast.FunctionDef, ast.ClassDef)):
                below.add(n.name)
            elif isinstance(n, ast.Assign):
                below |= {x.id for t in n.targets for x in ast.walk(t) if isinstance(x, ast.Name)}
    used = {x.id for n in body if n.lineno < banner for x in ast.walk(n) if isinstance(x, ast.Name)}
    return used & below, src


@pytest.mark.parametrize("script", ["td3bc_pp.py", "bear_pp.py"])
def test_banner_names_every_name_the_method_calls_from_below_it(script):
    """Copying only the part above the banner does not run: the banner lists what it calls from below."""
    names, src = names_above_banner_defined_below(os.path.join(ROOT, script))
    banner = re.search(r"# Infrastructure a reader can skip.*?# =+", src, flags=re.S).group(0).replace("\n# ", " ")
    listed = re.search(r"The method above calls ([^;]*);", banner).group(1).replace(" and ", ", ")
    assert {n.strip() for n in listed.split(",")} == names and f"`python {script}` starts at" in banner


def cost_column():
    """{variant name: seconds per 10,000 updates} from the study column of docs/performance.md's cost table."""
    with open(os.path.join(ROOT, "docs", "performance.md")) as f:
        text = f.read()
    table = re.search(r"<!-- cost table -->\n(.*?)\n\n", text, flags=re.S).group(1)
    out = {}
    for row in table.splitlines()[2:]:
        cells = [c.strip() for c in row.strip("|").split("|")]
        for name, cell in zip(cells[0].split(" / "), cells[-1].split(" / ")):
            out[name.strip()] = int(re.sub(r"[^\d]", "", cell))
    return out


def test_cost_table_is_what_the_committed_studies_measured():
    """docs/performance.md's per-10k cost in the study is 10,000 / the median updates/s over the finished runs of
    docs/results/studies/*/study.json and the one-seed BEAR study kept as history (report.py's "Measured speed"),
    and reproduce.py's estimate uses the same medians."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import report as RR
    import reproduce as RP
    folders, _, _ = RR.load_folders(sorted(glob.glob(os.path.join(ROOT, "docs", "results", "studies", "*")))
                                    + [os.path.join(ROOT, "docs", "results", "history", "walker2d-ER7-s0-bear")])
    speeds = {RP.VARIANTS[s].name: u for s, (_, u) in RR.speeds(folders).items()}
    assert cost_column() == {name: round(10_000 / u) for name, u in speeds.items()}
    measured = {s: u for s, u in RP.MEASURED_UPDATES_PER_S.items() if not RP.VARIANTS[s].top_percent}
    assert {RP.VARIANTS[s].name: u for s, u in measured.items()} == {name: round(u) for name, u in speeds.items()}
    # %BC and %TD3+BC run BC's and TD3+BC's update on fewer rows: the same speed
    assert (RP.MEASURED_UPDATES_PER_S["pct_bc"], RP.MEASURED_UPDATES_PER_S["pct_td3bc"]) == (measured["bc"], measured["td3bc"])


@pytest.mark.skipif(not os.path.exists(os.path.join(ROOT, ".git")) or subprocess.run(
    ["git", "-C", ROOT, "status"], capture_output=True).returncode != 0, reason="needs the git checkout and git")
def test_tracked_files_stay_under_20_mb():
    """A class clones this: the files in the tree (what `git clone --depth 1` checks out) stay under 20 MB."""
    names = subprocess.run(["git", "-C", ROOT, "ls-files", "-z"], capture_output=True, check=True).stdout
    size = sum(os.path.getsize(os.path.join(ROOT, n)) for n in names.decode().split("\0")
               if n and os.path.isfile(os.path.join(ROOT, n)))
    assert size < 20e6, f"{size / 1e6:.1f} MB tracked; move finished runs' large files out (they stay in git)"


def test_committed_studies_json_is_readable():
    for path in glob.glob(os.path.join(ROOT, "docs", "results", "*", "*", "study.json")) + \
            glob.glob(os.path.join(ROOT, "docs", "results", "*", "study.json")):
        with open(path) as f:
            assert json.load(f)["format"] == "study-v1"


def readme_block(name):
    """The command lines of README's fenced block after `<!-- ci:NAME -->`, as .ci/run reads them."""
    with open(os.path.join(ROOT, "README.md")) as f:
        text = f.read()
    block = re.search(rf"<!-- ci:{name} -->\n```\w*\n(.*?)\n```", text, flags=re.S).group(1)
    return [c for c in (re.sub(r"\s*#.*$", "", line).strip() for line in block.splitlines()) if c]


def test_one_install_recipe_everywhere():
    """CI runs README's install, run and test blocks as written (.ci/run reads them out of README), and the
    other pages that tell how to install give README's pip line, not a recipe of their own."""
    install, run, test = (readme_block(b) for b in ("install", "run", "test"))
    pip = [c for c in install if c.startswith("pip install")]
    assert pip == ["pip install torch==2.13.0 -r requirements.txt"] and "venv" in install[0]
    assert run == ["python td3bc_pp.py", "python bear_pp.py"]
    assert test[-1] == "python -m pytest -q tests"
    with open(os.path.join(ROOT, ".ci", "run")) as f:
        ci = f.read()
    assert all(f'eval "$(readme {b})"' in ci for b in ("install", "test")) and "< <(readme run)" in ci
    for page in ("requirements.txt", os.path.join("docs", "lab.md")):
        with open(os.path.join(ROOT, page)) as f:
            text = f.read()
        assert pip[0] in text, page
        assert all(c == pip[0] for c in re.findall(r"pip install [^`\n]*", text) if "torch" in c), page
    with open(os.path.join(ROOT, "README.md")) as f:
        assert len(f.read().splitlines()) <= 100  # README: what it is, install, run, test, where to read more
